"""The sim bridge in this process, its tick thread stopped and ticks driven by hand: what it
publishes when a command arrives while the twin steps."""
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
        bridge._tick_once(0.0, time.monotonic())
        late[-1].join()
    # the first sample is the reset state (no step, 0 V); each later one carries the voltage
    # its step was driven with - it carried the command that arrived during that step
    assert published == [0.0] + stepped[1:], (published, stepped)
    assert stepped[1:] == [0.5, 1.0, 1.5, 2.0]


def test_a_dead_tick_thread_leaves_0_v_and_an_error_on_diagnostics(bridge):
    # it said OK ("episode 0") while no joint state was published any more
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
    # Ctrl-C published no end record: the learner kept the episode open, and the restarted
    # bridge (numbering from 0 again) let it join the next run's episode of that number
    events, stamps = [], []
    bridge._publish_event = events.append
    bridge._publish_state = lambda stamp_ns, state, applied_v: stamps.append(stamp_ns)
    bridge.logic.phase = "start"                  # the next tick begins an episode
    for _ in range(5):
        bridge._tick_once(0.0, time.monotonic())
    assert [e.event for e in events] == ["start"]
    bridge.close()
    start, end = events
    assert (end.event, end.episode, end.terminated, end.truncated) == ("end", 0, False, True)
    assert end.stamp_ns == stamps[-1] and end.tick == start.tick + 4
    bridge._end_running_episode("again")               # nothing is running any more
    assert len(events) == 2


class _HomingRobot:
    """A device whose reset() asks for homing (like SerialBackend), at rest at the centre."""
    seq = 0

    def reset(self, seed):
        return False

    def write(self, voltage_v):
        pass

    def read(self, timeout_s):
        from rthcp_core.hardware.backends import Sample
        self.seq += 1
        return Sample(self.seq, self.seq * 0.02, self.seq * 0.02, self.seq * 0.02,
                      np.zeros(2), np.zeros(2), 0.0)

    def close(self):
        pass


def test_a_reset_call_while_homing_is_ignored_and_does_not_end_the_next_episode(bridge):
    # the request survived homing: the next episode ended at its first tick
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
        bridge._tick_once(0.0, time.monotonic())
    assert answers[0].startswith("episode 0 ends") and answers[1].startswith("ignored"), answers
    assert [(e.event, e.episode) for e in events] == [("start", 0), ("end", 0), ("start", 1)]
    assert bridge.logic.phase == "episode" and bridge.logic.episode_tick > 10


def test_a_late_sim_tick_thread_catches_up_one_state_per_slot(bridge, monkeypatch):
    # the executor and planner count ticks from stamps: stamped with the wake-up time, or
    # with a schedule restarted after an overrun, a late thread made skipped ticks (720 and
    # 1,673 dropped actions in a 15-minute demo on this stalling VM) though the twin had
    # skipped nothing. Now the missed slots run at once, each stamped with its slot.
    from rthcp_ros import bridge_node
    stamps, wakes = [], []
    bridge._publish_state = lambda stamp_ns, state, applied_v: stamps.append(stamp_ns)
    clock = {"now": 100.0}
    stall_at = {3: 0.065, 8: 0.3}                 # a 65 ms stall, then one past catch-up
    monkeypatch.setattr(bridge_node.time, "monotonic", lambda: clock["now"])

    def sleep(duration_s):
        clock["now"] += duration_s + stall_at.pop(len(stamps), 0.0)

    monkeypatch.setattr(bridge_node.time, "sleep", sleep)
    tick_once = bridge._tick_once

    def counted(timeout_s, wake_s, slot_s=None):
        wakes.append(wake_s)
        tick_once(timeout_s, wake_s, slot_s)
        if len(stamps) == 14:
            bridge._stop.set()

    monkeypatch.setattr(bridge, "_tick_once", counted)
    bridge._stop.clear()
    bridge._run_ticks()
    steps = np.round(np.diff(stamps) / 20_000_000).astype(int).tolist()
    assert steps[:7] == [1] * 7                   # the 65 ms stall: caught up, slot by slot
    assert min(np.diff(wakes[:8])) < 0.001        # ... the missed slots ran at once
    assert steps[7] >= 15 and steps[8:] == [1] * 5  # 0.3 s: the schedule started over
    assert bridge.schedule_restarts == 1


def test_a_device_streaming_while_the_bridge_waits_for_subscribers_is_drained(bridge):
    # nothing read the port while wait_for_subscribers held the first tick: the first
    # ticks replayed the States the port had buffered meanwhile (or lost some to overflow)
    import dataclasses
    reads = []

    class Streaming:
        def read(self, timeout_s):
            reads.append(timeout_s)
            time.sleep(min(timeout_s, 0.02))
            return object()

    sim_params, sim_backend = bridge.params, bridge.logic.backend
    bridge.params = dataclasses.replace(bridge.params, backend="serial")
    bridge.logic.backend = Streaming()
    bridge._idle_wait(0.1)
    assert bridge.states_dropped_waiting == len(reads) >= 1   # every one read was dropped
    bridge.params, bridge.logic.backend = sim_params, sim_backend
    assert bridge.values(fresh=True)["states_dropped_waiting"] == len(reads)
