"""The sim bridge in this process, its tick thread stopped and ticks driven by hand: what it
publishes when a command arrives while the twin steps, how it ends, what it reports. The tick
thread's schedule and stamps without ROS are in test/graph/test_bridge_clock.py."""
from __future__ import annotations

import threading
import time

import numpy as np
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
    read = bridge.logic.backend.read

    def read_with_a_late_command(timeout_s):
        stepped.append(bridge.logic.backend._voltage_v)            # what env.step is driven with
        sample = read(timeout_s)
        # the executor's command for the previous state, 20 ms late, lands mid-step
        command = threading.Thread(target=bridge.on_command, args=(
            Float64MultiArray(data=[0.5 * len(stepped)]),))
        command.start()
        command.join(0.2)
        late.append(command)
        return sample

    bridge.logic.backend.read = read_with_a_late_command
    bridge._publish_state = lambda stamp_ns, state, applied_v: published.append(applied_v)
    for _ in range(5):
        bridge.ticks.tick_once(0.0, time.monotonic())
        late[-1].join()
    # the first sample is the reset state (no step, 0 V); each later one carries the voltage
    # its step was driven with - it carried the command that arrived during that step
    assert published == [0.0] + stepped[1:], (published, stepped)
    assert stepped[1:] == [0.5, 1.0, 1.5, 2.0]


def test_a_dead_tick_thread_leaves_0_v_and_an_error_on_diagnostics(bridge):
    # not OK ("episode 0") once no joint state is published any more
    assert bridge.collect()[0] == bridge.diagnostics.OK
    bridge.logic.backend.write(2.0)
    bridge.logic.written_v = 2.0

    def broken_read(timeout_s):
        raise RuntimeError("twin exploded")

    bridge.logic.backend.read = broken_read
    bridge._stop.clear()
    with pytest.raises(RuntimeError, match="twin exploded"):
        bridge._loop()
    assert bridge.logic.backend._voltage_v == 0.0
    level, message, values = bridge.collect()
    assert level == bridge.diagnostics.ERROR and "twin exploded" in message
    assert values["tick_error"] == "RuntimeError: twin exploded"


def test_stopping_the_bridge_mid_episode_publishes_a_truncated_end_record(bridge):
    # without an end record the learner keeps the episode open, and a restarted bridge
    # (numbering from 0 again) lets it join the next run's episode of that number
    events, stamps = [], []
    bridge._publish_event = events.append
    bridge._publish_state = lambda stamp_ns, state, applied_v: stamps.append(stamp_ns)
    bridge.logic.phase = "start"                  # the next tick begins an episode
    for _ in range(5):
        bridge.ticks.tick_once(0.0, time.monotonic())
    assert [e.event for e in events] == ["start"]
    bridge.close()
    start, end = events
    assert (end.event, end.episode, end.terminated, end.truncated) == ("end", 0, False, True)
    assert end.stamp_ns == stamps[-1] and end.tick == start.tick + 4
    bridge.ticks.end_running_episode("again")          # nothing is running any more
    assert len(events) == 2


class _HomingRobot:
    """A device whose reset() asks for homing (like SerialBackend), at rest at the centre."""
    seq = 0

    def reset(self, seed):
        return False

    def write(self, voltage_v):
        pass

    def read(self, timeout_s):
        from rthcp_core.hardware.backend import Sample
        self.seq += 1
        return Sample(self.seq, self.seq * 0.02, self.seq * 0.02, self.seq * 0.02,
                      np.zeros(2), np.zeros(2), 0.0)

    def close(self):
        pass


def test_a_reset_call_while_homing_is_ignored_and_does_not_end_the_next_episode(bridge):
    # a request kept through homing would end the next episode at its first tick
    from std_srvs.srv import Trigger
    bridge.logic.backend = _HomingRobot()
    events = []
    bridge._publish_event = events.append
    bridge._publish_state = lambda *args: None
    bridge.logic.phase, bridge.logic.episode = "start", 0   # the tick thread may have begun one already
    answers = []
    for i in range(60):
        if i == 10 or (bridge.logic.phase == "homing" and len(answers) == 1):
            answers.append(bridge.on_reset(Trigger.Request(), Trigger.Response()).message)
        bridge.ticks.tick_once(0.0, time.monotonic())
    assert answers[0].startswith("episode 0 ends") and answers[1].startswith("ignored"), answers
    assert [(e.event, e.episode) for e in events] == [("start", 0), ("end", 0), ("start", 1)]
    assert bridge.logic.phase == "episode" and bridge.logic.episode_tick > 10


def test_the_node_reports_its_tick_threads_values(bridge):
    bridge.ticks.states_dropped_waiting = 3
    bridge.ticks.schedule.restarts = 2
    values = bridge.values(fresh=True)
    assert values["states_dropped_waiting"] == 3 and values["schedule_restarts"] == 2
    assert values["backend"] == "sim" and values["realtime"] == bridge.realtime
    assert bridge.ticks.simulated and bridge.ticks.lock is bridge._lock
