"""rthcp_ros.launcher: starting, stopping and killing processes, their logs and exit
status, domain ids (tiny Python processes, no ROS); then the Probe over real DDS."""
from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rthcp_core.graph.diagnostics import diagnostic_values
from rthcp_ros import launcher

from harness import new_domain_id

#: a process that ends cleanly on SIGINT, with exit status 3
CLEAN = """
import os, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
print("ready", os.environ.get("ROS_DOMAIN_ID"), os.environ.get("PYTHONUNBUFFERED"),
      os.getcwd(), os.getsid(0) == os.getpid(), flush=True)
try:
    time.sleep(60)
except KeyboardInterrupt:
    print("clean shutdown", flush=True)
    sys.exit(3)
"""

#: a process that ignores SIGINT (a node stuck in its shutdown)
STUCK = """
import signal, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
print("ready", flush=True)
time.sleep(60)
print("never", flush=True)
"""

#: a launcher that starts a sleeping child, says its pid, and waits to be killed
PARENT = """
import sys, time
from pathlib import Path
from rthcp_ros import launcher
child = launcher.start_process("child", [sys.executable, "-c",
                                         "import time; print('child up', flush=True); "
                                         "time.sleep(60)"],
                               Path(sys.argv[1]), launcher.node_env(7))
assert child.wait_log("child up", 60)
print(child.popen.pid, flush=True)
time.sleep(60)
"""


def _start(tmp_path: Path, script: str, name: str = "tiny") -> launcher.NodeProcess:
    return launcher.start_process(name, [sys.executable, "-c", script],
                                  tmp_path / f"{name}.log", launcher.node_env(42),
                                  cwd=tmp_path)


def _gone(pid: int) -> bool:
    """Ended: no such process, or a zombie that its new parent has not reaped yet."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat[stat.rindex(")") + 2] in "ZX"


def test_stop_sends_sigint_and_returns_the_exit_status(tmp_path):
    proc = _start(tmp_path, CLEAN)
    assert proc.wait_log("ready", 60), proc.log()
    # its domain and unbuffered output, started in the given directory, in its own session
    assert f"ready 42 1 {tmp_path} True" in proc.log(), proc.log()
    assert proc.running() and proc.returncode is None
    t0 = time.monotonic()
    assert proc.stop(timeout_s=30.0) == 3
    assert time.monotonic() - t0 < 25.0
    assert proc.interrupted and not proc.killed and not proc.running()
    assert proc.returncode == 3 and "clean shutdown" in proc.log()
    assert proc.stop(timeout_s=1.0) == 3          # ended already: nothing sent, same status


def test_a_process_that_ignores_sigint_is_killed_after_the_timeout(tmp_path):
    proc = _start(tmp_path, STUCK)
    assert proc.wait_log("ready", 60), proc.log()
    t0 = time.monotonic()
    assert proc.stop(timeout_s=1.0) == -signal.SIGKILL
    assert time.monotonic() - t0 >= 1.0
    assert proc.interrupted and proc.killed and "never" not in proc.log()


def test_sigint_is_sent_once_and_kill_returns_the_status(tmp_path):
    proc = _start(tmp_path, STUCK)
    assert proc.wait_log("ready", 60), proc.log()
    sent = []
    real_send = proc.popen.send_signal
    proc.popen.send_signal = lambda sig: (sent.append(sig), real_send(sig))
    proc.interrupt()
    proc.interrupt()                   # a second SIGINT would cut a node's shutdown short
    assert sent == [signal.SIGINT] and proc.running()
    assert proc.kill() == -signal.SIGKILL and proc.killed
    assert sent == [signal.SIGINT, signal.SIGKILL]
    assert proc.kill() == -signal.SIGKILL                         # ended: just the status
    proc.interrupt()
    assert sent == [signal.SIGINT, signal.SIGKILL]


def test_wait_log_returns_at_once_when_the_process_ended_without_the_text(tmp_path):
    proc = _start(tmp_path, "print('something else', flush=True)")
    t0 = time.monotonic()
    assert not proc.wait_log("ready", timeout_s=60.0)
    assert time.monotonic() - t0 < 30.0 and proc.popen.wait(30) == 0
    assert proc.wait_log("something else", timeout_s=0.0)
    missing = launcher.NodeProcess("none", proc.popen, tmp_path / "no" / "such.log")
    assert missing.log() == ""


def test_a_started_process_dies_with_the_process_that_started_it(tmp_path):
    if launcher._PARENT_DEATH_HOOK is None:
        pytest.skip("no prctl(PR_SET_PDEATHSIG) here")
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path / "child.log")],
                              cwd=launcher.REPO, stdout=subprocess.PIPE, text=True)
    try:
        child_pid = int(parent.stdout.readline())
        assert not _gone(child_pid)
        parent.kill()                               # no shutdown code runs in the parent
        parent.wait(30)
        deadline = time.monotonic() + 30.0
        while not _gone(child_pid):
            assert time.monotonic() < deadline, f"child {child_pid} outlived its parent"
            time.sleep(0.05)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        parent.stdout.close()


def test_node_command_names_the_module_its_params_file_and_overrides(tmp_path):
    cmd = launcher.node_command("bridge", ["backend:=sim", "ticks:=3"], repo=tmp_path)
    assert cmd == [sys.executable, "-m", "rthcp_ros.bridge_node", "--ros-args",
                   "--params-file", str(tmp_path / "config" / "bridge.yaml"),
                   "-p", "backend:=sim", "-p", "ticks:=3"]
    assert launcher.node_command("planner", params_file=False)[-1] == "--ros-args"
    assert launcher.node_command("planner", params_file=tmp_path / "p.yaml")[-1] \
        == str(tmp_path / "p.yaml")
    assert launcher.node_command("executor")[5] == str(launcher.REPO / "config" / "executor.yaml")


def test_node_env_sets_the_domain_and_keeps_the_rest():
    env = launcher.node_env(17, {"PATH": "/bin", "ROS_DOMAIN_ID": "3"})
    assert env == {"PATH": "/bin", "ROS_DOMAIN_ID": "17", "PYTHONUNBUFFERED": "1"}


@pytest.mark.parametrize("bad", [-1, 233, 1000, True, 1.5])
def test_a_bad_domain_id_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match=rf"--domain-id {bad}: must be in 0\.\.232"):
        launcher.validate_domain_id(bad)
    with pytest.raises(ValueError, match=rf"ROS_DOMAIN_ID {bad}: must be"):
        launcher.node_env(bad)


def test_good_domain_ids_pass_and_map_to_their_discovery_port():
    assert [launcher.validate_domain_id(d) for d in (0, 120, 232)] == [0, 120, 232]
    assert launcher.discovery_port(0) == 7410 and launcher.discovery_port(232) == 65410


def test_pick_domain_id_skips_a_domain_in_use():
    busy, free = 231, 230                   # ports above the ephemeral range, no graph's
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", launcher.discovery_port(busy)))
        assert launcher.domain_in_use(busy)
        assert launcher.pick_domain_id([busy, free]) == free
        assert launcher.pick_domain_id([busy]) == busy      # all in use: the last tried
        assert launcher.pick_domain_id(iter([busy] * 50 + [free]), tries=20) == busy
    assert not launcher.domain_in_use(busy)
    with pytest.raises(ValueError, match="no candidate"):
        launcher.pick_domain_id([])


def test_summary_from_log_takes_the_last_readable_summary():
    assert launcher.summary_from_log("x\nSUMMARY {\"a\": 1}\nSUMMARY {\"a\": 2}\n") == {"a": 2}
    assert launcher.summary_from_log("SUMMARY {\"a\": 1}\nSUMMARY {cut") == {"a": 1}
    assert launcher.summary_from_log("no summary") is None


def test_the_probe_refuses_a_topic_it_cannot_watch():
    with pytest.raises(ValueError, match="plans"):
        launcher.Probe(5, watch=("diagnostics", "plans"))
    with pytest.raises(ValueError, match="domain 300"):
        launcher.Probe(300)


# ---------------------------------------------------------------------------- over DDS

def test_the_probe_keeps_the_newest_parsed_values_per_node():
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import String

    from rthcp_ros import common

    def array(node: str, **values) -> DiagnosticArray:
        status = DiagnosticStatus(name=f"rthcp/{node}", values=[
            KeyValue(key=k, value=v) for k, v in diagnostic_values(values)])
        return DiagnosticArray(status=[status])

    domain = new_domain_id()
    heard: list[tuple[str, dict]] = []
    probe = launcher.Probe(domain, name="launcher_probe", watch=("diagnostics", "episode"),
                           on_status=lambda node, values: heard.append((node, values)))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("talker", context=context)
        diag_pub = node.create_publisher(DiagnosticArray, common.DIAGNOSTICS,
                                         common.DIAGNOSTICS_QOS)
        episode_pub = node.create_publisher(String, common.EPISODE, common.EPISODE_QOS)
        record = '{"event":"start","episode":0,"tick":0,"stamp_ns":1,"evaluation":false}'
        episode_pub.publish(String(data=record))            # latched: heard once matched
        assert probe.wait_for(lambda: diag_pub.get_subscription_count() >= 1, 30)

        def newest_heard() -> bool:
            diag_pub.publish(array("bridge", ticks=10, phase="homing", connected=True))
            diag_pub.publish(array("bridge", ticks=11, phase="episode", connected=False,
                                   last_return=math.nan, firmware=None))
            diag_pub.publish(array("planner", d=4, t_i_ms_p99=48.75))
            return probe.diag("bridge", "ticks") == 11 and probe.diag("planner", "d") == 4

        assert probe.wait_for(newest_heard, 30), probe.diagnostics
        assert probe.wait_for(lambda: probe.episodes, 30)
        with probe.lock:
            bridge = dict(probe.diagnostics["bridge"])
            planner = dict(probe.diagnostics["planner"])
            heard_nodes = {name for name, _ in heard}
        assert bridge["phase"] == "episode" and bridge["connected"] is False
        assert math.isnan(bridge["last_return"]) and bridge["firmware"] is None
        assert type(bridge["ticks"]) is int and planner == {"d": 4, "t_i_ms_p99": 48.75}
        assert probe.episodes[0] == record and heard_nodes == {"bridge", "planner"}
        assert probe.diag("executor", "gaps", "none yet") == "none yet"
        assert probe.commands == [] and probe.joint_states == 0          # not watched
        node.destroy_node()
    finally:
        probe.close()
        rclpy.try_shutdown(context=context)
