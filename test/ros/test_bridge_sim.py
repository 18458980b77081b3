"""The sim bridge in this process, its tick thread stopped and ticks driven by hand: what it
publishes when a command arrives while the twin steps."""
from __future__ import annotations

import threading
import time

import pytest

from harness import new_domain_id


@pytest.fixture
def bridge():
    import rclpy
    rclpy.init(args=["bridge", "--ros-args", "-p", "realtime_priority:=0"],
               domain_id=new_domain_id())
    from rthcp_ros.bridge_node import BridgeNode
    node = BridgeNode()
    node._stop.set()
    node._thread.join()
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


def test_a_command_arriving_while_the_twin_steps_is_not_published_as_its_voltage(bridge):
    from std_msgs.msg import Float64MultiArray
    stepped, published, late = [], [], []
    read = bridge.backend.read

    def read_with_a_late_command(timeout_s):
        stepped.append(bridge.backend._voltage_v)            # what env.step is driven with
        sample = read(timeout_s)
        # the executor's command for the previous state, 20 ms late, lands mid-step
        command = threading.Thread(target=bridge.on_command, args=(
            Float64MultiArray(data=[0.5 * len(stepped)]),))
        command.start()
        command.join(0.2)
        late.append(command)
        return sample

    bridge.backend.read = read_with_a_late_command
    bridge._publish_state = lambda stamp_ns, state, applied_v: published.append(applied_v)
    for _ in range(5):
        bridge._tick_once(0.0, time.monotonic())
        late[-1].join()
    # the first sample is the reset state (no step, 0 V); each later one carries the voltage
    # its step was driven with - it carried the command that arrived during that step
    assert published == [0.0] + stepped[1:], (published, stepped)
    assert stepped[1:] == [0.5, 1.0, 1.5, 2.0]


def test_a_dead_tick_thread_leaves_0_v_and_an_error_on_diagnostics(bridge):
    # it said OK ("episode 0") while no joint state was published any more
    assert bridge.collect()[0] == bridge.diagnostics.OK
    bridge.backend.write(2.0)
    bridge._written_v = 2.0

    def broken_read(timeout_s):
        raise RuntimeError("twin exploded")

    bridge.backend.read = broken_read
    bridge._stop.clear()
    with pytest.raises(RuntimeError, match="twin exploded"):
        bridge._loop()
    assert bridge.backend._voltage_v == 0.0
    level, message, values = bridge.collect()
    assert level == bridge.diagnostics.ERROR and "twin exploded" in message
    assert values["tick_error"] == "RuntimeError: twin exploded"
