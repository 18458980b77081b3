"""The bridge's tick thread without ROS: SimSchedule, RosClock and BridgeTicker.

Time is a fake clock whose sleep advances it (by the stalls a test injects), so every wake,
slot and stamp is exact. The twin is SimBackend; the device a scripted one whose States
carry the device and host times the test gives.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from rthcp_core.config import SafetyConfig, TaskConfig
from rthcp_core.graph.bridge_clock import (SERIAL_KEYS, SIM_CATCH_UP_S, SUBSCRIBERS_SETTLE_S,
                                           BridgeTicker, RosClock, SimSchedule, serial_values)
from rthcp_core.graph.bridge_logic import BridgeLogic
from rthcp_core.hardware.backend import Sample, SimBackend
from rthcp_core.hardware.serial_backend import DeviceClock

PERIOD_NS = 20_000_000
ROS_OFFSET_NS = 1_700_000_000_000_000_000      # ROS time - time.monotonic


class FakeClock:
    """time.monotonic and time.sleep of a host that stalls: ``stall()`` is added to each
    sleep (the thread woke that much late)."""

    def __init__(self, now: float = 100.0, stall=lambda: 0.0) -> None:
        self.now = now
        self.stall = stall
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, duration_s: float) -> None:
        self.sleeps.append(duration_s)
        self.now += duration_s + self.stall()

    def ns(self) -> int:
        return int(round(self.now * 1e9))


class Logger:
    def __init__(self) -> None:
        self.infos: list[str] = []
        self.warnings: list[str] = []

    def info(self, message: str) -> None:
        self.infos.append(message)

    def warning(self, message: str) -> None:
        self.warnings.append(message)


class Device:
    """A streaming device at rest (``state``); ``log`` (shared with the test) records the
    writes. State k is measured at device time 20 ms k and arrives at ``host_s`` + 20 ms k +
    ``delays[k]`` (0 beyond the list), stamped as SerialBackend does (a DeviceClock, here
    without drift). With a ``clock``, it reads k + 1 ms after the arrival of State k (the
    time until the tick publishes it)."""

    def __init__(self, log: list, clock: FakeClock | None = None, delays=None,
                 host_s: float = 100.0) -> None:
        self.log = log
        self.clock = clock
        self.delays = list(delays or [])
        self.host_s = host_s
        self.state = np.zeros(4)
        self.seq = -1
        self.device_clock = DeviceClock(drift_ppm=0.0)
        self.read_locked: list[bool] = []
        self.lock: threading.Lock | None = None

    def reset(self, seed=None) -> bool:
        return False

    def write(self, voltage_v: float) -> None:
        self.log.append(("write", voltage_v))

    def read(self, timeout_s: float) -> Sample:
        if self.lock is not None:
            self.read_locked.append(self.lock.locked())
        self.seq += 1
        device_s = 0.02 * self.seq
        delay_s = self.delays[self.seq] if self.seq < len(self.delays) else 0.0
        arrival_s = self.host_s + device_s + delay_s
        if self.clock is not None:
            self.clock.now = arrival_s + 0.001 * (self.seq + 1)
        stamp_s = self.device_clock.map(device_s, arrival_s)
        return Sample(self.seq, device_s, arrival_s, stamp_s, self.state[:2].copy(),
                      self.state[2:].copy(), 0.0)

    def close(self) -> None:
        pass

    def diagnostics(self) -> dict:
        return {**{key: 0 for key in SERIAL_KEYS}, "connected": True, "phase": "streaming",
                "parser": {"errors": 0}}


def ticker_for(backend, *, simulated: bool, clock: FakeClock | None = None,
               task: TaskConfig | None = None, log: list | None = None, **kwargs):
    """A BridgeTicker whose publish functions append to ``log``: ("state", stamp_ns,
    applied_v) and (event.event, stamp_ns)."""
    clock = clock if clock is not None else FakeClock()
    log = log if log is not None else []
    logic = BridgeLogic(backend, task if task is not None else TaskConfig(episode_steps=500),
                        SafetyConfig(), simulated=simulated, logger=Logger())
    ros = RosClock(lambda: clock.ns() + ROS_OFFSET_NS, monotonic_ns=clock.ns)
    ticker = BridgeTicker(logic, threading.Lock(), ros,
                          lambda stamp_ns, state, applied_v: log.append(
                              ("state", stamp_ns, applied_v)),
                          lambda event: log.append((event.event, event.stamp_ns)),
                          clock=clock, sleep=clock.sleep, **kwargs)
    return ticker, log


def opened_sim(seed: int = 0) -> SimBackend:
    sim = SimBackend(seed=seed)
    sim.open()
    return sim


def state_stamps(log: list) -> list[int]:
    return [entry[1] for entry in log if entry[0] == "state"]


# --------------------------------------------------------------------------- SimSchedule

def test_the_sim_schedule_sleeps_until_each_slot():
    clock = FakeClock()
    schedule = SimSchedule(0.02, clock, clock.sleep)
    schedule.start()
    ticks = [schedule.wait() for _ in range(5)]
    assert [slot for _, slot in ticks] == pytest.approx([100.0 + 0.02 * k for k in range(5)])
    assert [wake for wake, _ in ticks] == pytest.approx([slot for _, slot in ticks])
    assert clock.sleeps == pytest.approx([0.02] * 4)      # the first slot is the start
    assert schedule.restarts == 0


def test_a_late_wake_runs_the_missed_slots_at_once_and_a_stall_restarts_the_schedule():
    clock = FakeClock()
    schedule = SimSchedule(0.02, clock, clock.sleep)
    schedule.start()
    schedule.wait()                               # slot 0 at 100.00
    clock.now += 0.065                            # descheduled for 65 ms
    ticks = [schedule.wait() for _ in range(4)]
    # slots 1-3 were due: they run at once, each one its own slot; slot 4 is slept for
    assert [slot for _, slot in ticks] == pytest.approx([100.02, 100.04, 100.06, 100.08])
    assert [wake for wake, _ in ticks[:3]] == pytest.approx([100.065] * 3)
    assert clock.sleeps == pytest.approx([0.015]) and schedule.restarts == 0
    clock.now += SIM_CATCH_UP_S + 0.05            # later than the catch-up allows
    wake, slot = schedule.wait()
    assert wake == slot == clock.now and schedule.restarts == 1   # started over at the wake
    assert schedule.wait()[1] == pytest.approx(slot + 0.02)
    assert schedule.restarts == 1


def test_the_first_wait_starts_the_schedule_when_start_was_not_called():
    clock = FakeClock(now=5.0)
    schedule = SimSchedule(0.02, clock, clock.sleep)
    assert schedule.wait() == (5.0, 5.0) and clock.sleeps == []


# --------------------------------------------------------------------------- RosClock

def test_the_ros_offset_comes_from_the_tightest_paired_reading():
    true_offset_ns = 7_000_000_000_000
    # (monotonic before, ROS reading at, monotonic after): preempted pairs read ROS time
    # far from their midpoint; the 2 us pair reads it at its midpoint
    pairs = [(1_000, 800_000, 901_000), (2_000_000, 2_050_000, 2_500_000),
             (3_000_000, 3_001_000, 3_002_000), (4_000_000, 4_700_000, 4_800_000),
             (5_000_000, 5_000_500, 5_600_000)]
    mono = iter([m for before, _, after in pairs for m in (before, after)])
    ros = iter([at + true_offset_ns for _, at, _ in pairs])
    clock = RosClock(lambda: next(ros), monotonic_ns=lambda: next(mono))
    assert clock.offset_ns == true_offset_ns
    assert clock.stamp_ns(3.5) == 3_500_000_000 + true_offset_ns


def test_refresh_follows_a_stepped_ros_clock():
    now = {"mono": 10_000, "offset": 5_000_000}
    clock = RosClock(lambda: now["mono"] + now["offset"], monotonic_ns=lambda: now["mono"])
    assert clock.offset_ns == 5_000_000
    now["offset"] += 1_000_000_000                # NTP stepped the ROS clock by 1 s
    assert clock.stamp_ns(0.0) == 5_000_000       # not followed until a refresh
    clock.refresh()
    assert clock.stamp_ns(0.0) == 1_005_000_000


def test_a_device_state_is_stamped_with_its_measurement_time_on_ros_time():
    # host = device + 50 s + the transport delay; the least delay (0.5 ms) is the offset
    # DeviceClock keeps, and the state's ROS stamp is that mapped time, not its arrival
    delays = [0.004, 0.0005, 0.003, 0.0005, 0.002, 0.006]
    ticker, log = ticker_for(Device([], delays=delays, host_s=50.0), simulated=False)
    ticker.logic.phase = "start"
    for _ in delays:
        ticker.tick_once(0.1, None)
    stamps = np.array(state_stamps(log)) - ROS_OFFSET_NS
    device_ns = np.arange(len(delays)) * PERIOD_NS
    expected_ns = device_ns + 50_000_000_000 + np.array([4_000_000] + [500_000] * 5)
    assert np.abs(stamps - expected_ns).max() <= 1_000, stamps - expected_ns
    assert ticker.jitter.deviation_s.max() > 0.001  # arrivals jitter, which the stamps do not


# --------------------------------------------------------------------------- the sim ticks

def test_a_late_sim_tick_thread_catches_up_one_state_per_slot():
    # the executor and planner count ticks from stamps: stamped with the wake-up time, or
    # with a schedule restarted after every overrun, a late thread would show them skipped
    # ticks (and dropped actions) though the twin skipped nothing. The missed slots run at
    # once, each stamped with its slot.
    log: list = []
    stall_at = {3: 0.065, 8: 0.3}                 # a 65 ms stall, then one past catch-up
    clock = FakeClock(stall=lambda: stall_at.pop(len(state_stamps(log)), 0.0))
    ticker, _ = ticker_for(opened_sim(), simulated=True, clock=clock, log=log)
    stop = threading.Event()
    wakes = []
    tick_once = ticker.tick_once

    def counted(timeout_s, wake_s, slot_s=None):
        wakes.append(wake_s)
        tick_once(timeout_s, wake_s, slot_s)
        if len(state_stamps(log)) == 14:
            stop.set()

    ticker.tick_once = counted
    ticker.run(stop)
    stamps = state_stamps(log)
    steps = np.round(np.diff(stamps) / PERIOD_NS).astype(int).tolist()
    assert steps[:7] == [1] * 7                   # the 65 ms stall: caught up, slot by slot
    assert min(np.diff(wakes[:8])) < 0.001        # ... the missed slots ran at once
    assert steps[7] >= 15 and steps[8:] == [1] * 5  # 0.3 s: the schedule started over
    assert ticker.schedule.restarts == 1
    assert ticker.values()["schedule_restarts"] == 1
    # each stamp names its slot: 100.00 + 20 ms k, then the restart at the wake, 100.46
    slots_s = [100.0 + 0.02 * k for k in range(8)] + [100.46 + 0.02 * k for k in range(6)]
    expected_ns = np.array([int(s * 1e9) for s in slots_s]) + ROS_OFFSET_NS
    assert np.abs(np.array(stamps) - expected_ns).max() <= 1_000
    assert ticker.jitter.overruns >= 1


def test_the_ros_offset_is_measured_again_when_a_reset_begins_not_within_an_episode():
    clock = FakeClock()
    step = {"ns": 0}
    ticker, log = ticker_for(opened_sim(), simulated=True, clock=clock,
                             task=TaskConfig(episode_steps=3))
    ticker.ros_clock.ros_now_ns = lambda: clock.ns() + ROS_OFFSET_NS + step["ns"]
    slots = []
    for k in range(6):
        if k == 1:
            step["ns"] = 1_000_000_000            # the ROS clock steps mid-episode
        slot_s = 100.0 + 0.02 * k
        slots.append(slot_s)
        ticker.tick_once(0.0, slot_s, slot_s)
    stamps = state_stamps(log)
    offsets = np.array(stamps) - np.array([int(s * 1e9) for s in slots])
    # ticks 0-3 are episode 0 (its end at tick 3); tick 4, episode 1's first, follows the
    # reset that began at it
    assert [e for e in log if e[0] != "state"] == [("start", stamps[0]), ("end", stamps[3]),
                                                    ("start", stamps[4])]
    assert offsets.tolist() == [ROS_OFFSET_NS] * 4 + [ROS_OFFSET_NS + 1_000_000_000] * 2


def test_a_sim_read_holds_the_lock_and_publishing_does_not():
    device = Device([])
    ticker, _ = ticker_for(device, simulated=True)
    device.lock = ticker.lock
    published_locked = []
    ticker.publish_state = lambda *args: published_locked.append(ticker.lock.locked())
    ticker.publish_event = lambda event: published_locked.append(ticker.lock.locked())
    ticker.logic.phase = "start"
    for k in range(3):
        ticker.tick_once(0.0, 100.0 + 0.02 * k)
    assert device.read_locked == [True] * 3
    assert published_locked == [False] * 4        # the start record and three states


def test_a_serial_read_is_made_without_the_lock():
    device = Device([])
    ticker, _ = ticker_for(device, simulated=False)
    device.lock = ticker.lock
    for _ in range(3):
        ticker.tick_once(0.1, None)
    assert device.read_locked == [False] * 3


# --------------------------------------------------------------------------- order in a tick

def test_a_keep_alive_write_follows_the_publish_and_a_changed_voltage_precedes_it():
    log: list = []
    device = Device(log)
    ticker, _ = ticker_for(device, simulated=False, log=log)
    logic = ticker.logic
    logic.phase = "start"
    ticker.tick_once(0.1, None)                   # the episode's first state, 0 V held
    assert [e[0] for e in log] == ["start", "state", "write"] and log[-1] == ("write", 0.0)
    logic.command(1.0)
    del log[:]
    ticker.tick_once(0.1, None)                   # 1 V held: published, then kept alive
    assert [e[0] for e in log] == ["state", "write"] and log[-1] == ("write", 1.0)
    del log[:]
    device.state[0] = 3.0                         # past the rotor limit: a trip
    ticker.tick_once(0.1, None)
    assert [e[0] for e in log] == ["write", "state", "end"] and log[0] == ("write", 0.0)


def test_a_command_arriving_while_the_state_is_published_wins_over_the_keep_alive():
    log: list = []
    device = Device(log)
    ticker, _ = ticker_for(device, simulated=False, log=log)
    ticker.logic.phase = "start"
    ticker.tick_once(0.1, None)
    ticker.logic.command(1.0)
    publish = ticker.publish_state

    def publish_and_command(stamp_ns, state, applied_v):
        publish(stamp_ns, state, applied_v)
        with ticker.lock:                         # the executor thread's on_command
            ticker.logic.command(2.0)

    ticker.publish_state = publish_and_command
    del log[:]
    ticker.tick_once(0.1, None)
    assert log[1:] == [("write", 2.0)]            # 1 V was not written again after it


# --------------------------------------------------------------------------- before the ticks

def test_a_device_streaming_while_the_bridge_waits_for_subscribers_is_drained():
    # unread while wait_for_subscribers holds the first tick, the port would buffer States
    # (or lose some to overflow), and the first ticks would replay them
    clock = FakeClock()
    reads = []

    class Streaming(Device):
        def read(self, timeout_s):
            reads.append(timeout_s)
            clock.now += min(timeout_s, 0.02)
            return object()

    ticker, _ = ticker_for(Streaming([]), simulated=False, clock=clock)
    ticker.idle_wait(0.1)
    assert ticker.states_dropped_waiting == len(reads) >= 1   # every one read was dropped
    assert sum(min(r, 0.02) for r in reads) == pytest.approx(0.1)
    assert ticker.values(fresh=True)["states_dropped_waiting"] == len(reads)


def test_the_sim_idle_wait_only_sleeps():
    clock = FakeClock()
    sim = opened_sim()
    ticker, _ = ticker_for(sim, simulated=True, clock=clock)
    ticker.idle_wait(0.05)
    assert clock.sleeps == [0.05] and sim._pending is not None   # nothing stepped or read
    assert ticker.states_dropped_waiting == 0


def test_the_first_tick_waits_for_its_subscribers_then_the_twin_restarts():
    clock = FakeClock()
    sim = opened_sim()
    ticker, log = ticker_for(sim, simulated=True, clock=clock)
    counts = iter([0, 0, 1, 2])
    matched = []

    def subscribers() -> int:
        count = next(counts, 2)
        if count >= 2 and not matched:
            matched.append(clock.now)
        return count

    stop = threading.Event()
    tick_once = ticker.tick_once
    first_tick = []

    def once(timeout_s, wake_s, slot_s=None):
        first_tick.append(wake_s)
        tick_once(timeout_s, wake_s, slot_s)
        stop.set()

    ticker.tick_once = once
    ticker.run(stop, 2, subscribers)
    assert ticker.logic.log.infos == ["waiting for 2 subscribers of /furuta/joint_states"]
    assert first_tick[0] >= matched[0] + SUBSCRIBERS_SETTLE_S
    assert first_tick[0] < matched[0] + SUBSCRIBERS_SETTLE_S + 0.1
    assert sim.episodes == 2                      # opened, then restarted for the first tick
    assert state_stamps(log) == [int(first_tick[0] * 1e9) + ROS_OFFSET_NS]


def test_a_stop_while_waiting_for_subscribers_ticks_nothing():
    clock = FakeClock()
    ticker, log = ticker_for(opened_sim(), simulated=True, clock=clock)
    stop = threading.Event()
    clock.stall = lambda: (stop.set(), 0.0)[1]
    ticker.run(stop, 1, lambda: 0)
    assert log == [] and ticker.logic.ticks == 0


# --------------------------------------------------------------------------- reporting

def test_serial_values_report_every_link_counter_and_sim_values_none():
    sim_ticker, _ = ticker_for(opened_sim(), simulated=True)
    sim_values = sim_ticker.values(realtime=True)
    assert sim_values["backend"] == "sim" and sim_values["realtime"] is True
    assert not [key for key in sim_values if key.startswith("serial_")]
    device = Device([])
    ticker, _ = ticker_for(device, simulated=False)
    values = ticker.values()
    assert values["backend"] == "serial"
    expected = {f"serial_{key}" for key in SERIAL_KEYS} | {
        "serial_parser_errors", "serial_rx_to_publish_ms_p50", "serial_rx_to_publish_ms_p99",
        "serial_rx_to_publish_ms_max"}
    assert expected <= set(values)
    assert serial_values({**device.diagnostics(), "parser": {"errors": 3}})[
        "serial_parser_errors"] == 3


def test_serial_percentiles_are_refreshed_by_the_tick_thread_once_a_diagnostics_period():
    clock = FakeClock()
    device = Device([], clock=clock)             # State k: read -> published in k + 1 ms
    ticker, _ = ticker_for(device, simulated=False, clock=clock, diagnostics_period_s=1.0)
    for _ in range(10):
        ticker.tick_once(0.1, None)
    assert ticker.values(fresh=True)["serial_rx_to_publish_ms_max"] == pytest.approx(10.0)
    # refreshed at the first State (host 100.0 s), not since: the next is due at 101.0 s
    assert ticker.values(fresh=False)["serial_rx_to_publish_ms_max"] == pytest.approx(1.0)
    for _ in range(50):
        ticker.tick_once(0.1, None)
    assert ticker.values(fresh=False)["serial_rx_to_publish_ms_max"] == pytest.approx(51.0)
    assert ticker.values(fresh=True)["serial_rx_to_publish_ms_max"] == pytest.approx(60.0)


def test_values_report_the_logic_the_safety_layer_and_the_ticks():
    log: list = []
    device = Device(log)
    ticker, _ = ticker_for(device, simulated=False, log=log)
    ticker.logic.phase = "start"
    ticker.tick_once(0.1, None)
    device.state[0] = 3.0
    ticker.tick_once(0.1, None)
    values = ticker.values()
    assert values["ticks"] == 2 and values["episodes_done"] == 1
    assert values["safety_tripped"] == "rotor_limit" and values["trips_rotor_limit"] == 1
    assert values["tick_error"] == "none" and values["schedule_restarts"] == 0


# --------------------------------------------------------------------------- failure, stop

def test_a_failed_tick_thread_keeps_its_error_and_commands_0_v():
    sim = opened_sim()
    ticker, _ = ticker_for(sim, simulated=True)
    ticker.logic.backend.write(2.0)
    ticker.logic.written_v = 2.0
    ticker.fail(RuntimeError("twin exploded"))
    assert ticker.tick_error == "RuntimeError: twin exploded"
    assert sim._voltage_v == 0.0 and ticker.logic.written_v == 0.0
    assert ticker.values()["tick_error"] == "RuntimeError: twin exploded"


def test_zero_on_a_failing_device_does_not_raise():
    class Broken(Device):
        def write(self, voltage_v):
            raise OSError("gone")

    ticker, _ = ticker_for(Broken([]), simulated=False)
    ticker.fail(OSError("gone"))                  # the 0 V write fails as well: no raise
    assert ticker.tick_error == "OSError: gone" and not ticker.lock.locked()


def test_the_running_episode_ends_once_with_a_truncated_record_at_its_newest_state():
    ticker, log = ticker_for(opened_sim(), simulated=True)
    ticker.logic.phase = "start"
    for k in range(5):
        ticker.tick_once(0.0, 100.0 + 0.02 * k)
    ticker.end_running_episode("bridge stopped")
    ticker.end_running_episode("again")           # nothing is running any more
    events = [e for e in log if e[0] != "state"]
    assert events == [("start", state_stamps(log)[0]), ("end", state_stamps(log)[-1])]
