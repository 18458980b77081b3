"""rthcp_ros.common, where a real DDS peer is needed: a stopping node's last messages."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from harness import new_domain_id

LISTENER = """
import rclpy
from std_msgs.msg import String
from rthcp_ros import common
rclpy.init()
node = rclpy.create_node("listener")
node.create_subscription(String, "/flush_test", lambda msg: None, common.COMMAND_QOS)
print("ready", flush=True)
rclpy.spin(node)
"""


def test_flush_publishers_waits_for_a_subscriber_to_acknowledge():
    """The last messages of a node that exits at once can be lost (the executor's final
    commands would be missing from the recorder's bag); run_node waits for the reliable
    subscribers' acknowledgements first. A subscriber stopped with SIGSTOP cannot
    acknowledge: the flush reports it, and succeeds once the subscriber runs again."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import String

    from rthcp_ros import common

    domain = new_domain_id()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    listener = subprocess.Popen([sys.executable, "-c", LISTENER], env=env,
                                stdout=subprocess.PIPE, text=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        assert listener.stdout.readline().strip() == "ready"
        node = rclpy.create_node("talker", context=context)
        publisher = node.create_publisher(String, "/flush_test", common.COMMAND_QOS)
        deadline = time.monotonic() + 30.0
        while publisher.get_subscription_count() < 1:
            assert time.monotonic() < deadline, "the listener was never discovered"
            time.sleep(0.05)
        publisher.publish(String(data="first"))
        assert common.flush_publishers(node, timeout_s=10.0)
        os.kill(listener.pid, signal.SIGSTOP)
        for k in range(20):
            publisher.publish(String(data=f"message {k}"))
        assert not common.flush_publishers(node, timeout_s=0.5)
        os.kill(listener.pid, signal.SIGCONT)
        assert common.flush_publishers(node, timeout_s=10.0)
        node.destroy_node()
    finally:
        os.kill(listener.pid, signal.SIGCONT)
        listener.terminate()
        try:
            listener.wait(10)
        except subprocess.TimeoutExpired:   # a helper slow to shut DDS down, not the test's
            listener.kill()                 # subject: it can take over 10 s on a loaded VM
            listener.wait()
        rclpy.try_shutdown(context=context)


def test_an_episode_record_it_cannot_parse_is_logged_and_ignored():
    """A RecursionError from a deeply nested record must not escape checked_episode_event:
    it would kill the executor or planner (spin_once is not guarded)."""
    from types import SimpleNamespace

    from rthcp_ros import common

    warnings: list[str] = []
    node = SimpleNamespace(get_logger=lambda: SimpleNamespace(warning=warnings.append))
    for text in ("[" * 2_000 + "]" * 2_000, "[" * 100_000 + "]" * 100_000,
                 '{"event":"end","episode":0,"tick":0,"stamp_ns":%d}' % 10 ** 30):
        assert common.checked_episode_event(node, SimpleNamespace(data=text)) is None
    assert len(warnings) == 3 and all(w.startswith("ignored episode record") for w in warnings)
