"""When the bridge ticks and how each state is stamped onto ROS time, without ROS.

``BridgeTicker`` is the bridge's tick thread: it runs ``BridgeLogic``'s steps of a tick
(``bridge_logic``'s module doc) under the node's lock, stamps each state and hands the state
and the episode records to the node's publish functions. Its clock, sleep and publish
functions are arguments, so a plain-Python test runs the sequence the robot runs.

Ticks: ``sim`` steps the twin from the tick thread on a wall-clock schedule (``SimSchedule``:
time.monotonic, sleep until the next period; rclpy timers jitter by milliseconds under
load). Each sim state is stamped with its slot in that schedule; a thread that woke late
runs the slots it missed at once, so the executor and planner, which count ticks from
stamps, see one state per slot. A stall beyond SIM_CATCH_UP_S restarts the schedule
instead (``schedule_restarts``): the twin waits, and the stamps show the ticks skipped.
``serial`` is paced by the device's stream, and its states are stamped with the device's
measurement time (``Sample.stamp_s``), not with the moment they happened to arrive.

Stamps: a state's time on time.monotonic becomes ROS time through ``RosClock``, one offset
measured at start and again whenever a reset begins (between episodes, so a ROS clock that
NTP steps is followed, but never within an episode). For the robot this is the second step
of one chain, device time -> time.monotonic -> ROS time; the first is
``serial_backend.DeviceClock``, kept with the serial link because it is per-State state of
that link (its drift allowance also decides whether the device restarted), while this
offset belongs to the host and is the same for both backends.

Order within a tick: an episode's start record is published before its state, its end
record after. On a tick that keeps the voltage the device already holds, the joint state is
published before that keep-alive write goes out; a changed voltage (a trip, a timeout) is
written first.

Before the first tick (``wait_for_subscribers``) the thread waits until the joint states
have that many subscribers, and one second more; a device streams meanwhile, and its States
are read and dropped (``states_dropped_waiting``).

Diagnostics: ``values`` is what the node reports on /diagnostics and in its SUMMARY:
BridgeLogic's counters, the tick jitter, the tick work (wake -> joint state published) and,
for serial, the link's counters (``serial_*``: sequence gaps, missed ticks, outages) and
``serial_rx_to_publish_ms_*``, the host's part of the serial path (State bytes read -> joint
state published).

Threads: ``lock`` serialises every call into BridgeLogic: the node's command and reset
callbacks (its executor thread) and the steps of a tick (the tick thread). A serial read is
made without it: it blocks, and SerialBackend is thread-safe. A sim read is made with it: it
steps the twin with the voltage written last, and a command arriving during the step must
not be published as the voltage of the step it missed. The lock is released while
publishing.
"""
from __future__ import annotations

import threading
import time
from typing import Any, Callable

import numpy as np

from rthcp_core.graph.bridge_logic import BridgeLogic
from rthcp_core.graph.diagnostics import Rolling, TickJitter
from rthcp_core.messages import EpisodeEvent
from rthcp_core.topics import JOINT_STATES

#: sim: a tick thread up to this late runs the missed slots at once (a short burst the
#: executor and planner absorb); later, the schedule starts over and the twin waits
SIM_CATCH_UP_S = 0.1
#: serial: how long one read waits for the next State before the loop checks for a stop
SERIAL_READ_TIMEOUT_S = 0.1
#: how long the subscribers wanted are waited for once they matched: discovery is mutual,
#: and their own topics (a planner's plans to the recorder) match meanwhile; with 0.5 s a
#: slow VM's recorder misses the first plans of a run
SUBSCRIBERS_SETTLE_S = 1.0
#: the idle wait before the first tick checks for its subscribers this often
IDLE_POLL_S = 0.05

#: SerialBackend.diagnostics() keys reported as ``serial_<key>``
SERIAL_KEYS = ("phase", "connected", "firmware", "states", "pending", "seq_gaps",
               "missed_ticks", "outage_missed_ticks", "seq_resets", "duplicate_states",
               "outages", "stalls", "stall_recoveries", "reconnect_attempts", "reconnects",
               "device_restarts", "late_hellos", "commands", "writes_dropped",
               "watchdog_states", "states_before_handshake", "unexpected_messages",
               "polled_reads", "outage_s_current", "outage_s_total", "outage_cause",
               "last_error", "last_fault")


def serial_values(diagnostics: dict[str, Any]) -> dict[str, Any]:
    """SerialBackend.diagnostics() as the bridge reports it: ``serial_<key>``."""
    values = {f"serial_{key}": diagnostics[key] for key in SERIAL_KEYS}
    values["serial_parser_errors"] = diagnostics["parser"]["errors"]
    return values


class SimSchedule:
    """The twin's tick slots on the wall clock, one every ``period_s`` (module doc).

    ``wait`` sleeps until the next slot and returns (wake, slot). A wake up to
    ``catch_up_s`` late returns the slots missed one after the other without sleeping; a
    later one starts the schedule over at the wake (counted in ``restarts``).
    """

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 catch_up_s: float = SIM_CATCH_UP_S) -> None:
        self.period_s = period_s
        self.catch_up_s = catch_up_s
        self.clock = clock
        self.sleep = sleep
        self.restarts = 0
        self._next_s: float | None = None

    def start(self) -> None:
        """The first slot is now."""
        self._next_s = self.clock()

    def wait(self) -> tuple[float, float]:
        """Sleep until the next slot: (when the thread woke, the slot it runs)."""
        if self._next_s is None:
            self.start()
        delay = self._next_s - self.clock()
        if delay > 0:
            self.sleep(delay)
        wake = self.clock()
        if wake - self._next_s > self.catch_up_s:   # stalled: start over
            self._next_s = wake
            self.restarts += 1
        slot = self._next_s
        self._next_s += self.period_s
        return wake, slot


class RosClock:
    """time.monotonic -> ROS time, by one offset (module doc, "Stamps").

    ``ros_now_ns`` reads ROS time (the node's clock). The offset is taken from the tightest
    of ``readings`` paired readings: a ROS reading between two monotonic ones is matched
    with their midpoint, and the shorter the pair, the less a preemption in between skews it.
    """

    def __init__(self, ros_now_ns: Callable[[], int],
                 monotonic_ns: Callable[[], int] = time.monotonic_ns, readings: int = 5) -> None:
        self.ros_now_ns = ros_now_ns
        self.monotonic_ns = monotonic_ns
        self.readings = readings
        self.offset_ns = self.measure()

    def measure(self) -> int:
        """ROS time - time.monotonic in ns, now."""
        best: tuple[int, int] | None = None
        for _ in range(self.readings):
            before = self.monotonic_ns()
            ros_ns = self.ros_now_ns()
            after = self.monotonic_ns()
            if best is None or after - before < best[0]:
                best = (after - before, ros_ns - (before + after) // 2)
        return best[1]

    def refresh(self) -> None:
        self.offset_ns = self.measure()

    def stamp_ns(self, monotonic_s: float) -> int:
        """The ROS time of a moment on time.monotonic."""
        return int(monotonic_s * 1e9) + self.offset_ns


class BridgeTicker:
    """The bridge's tick thread around one ``BridgeLogic`` (module doc).

    ``lock`` is the one the node holds around its own calls into ``logic``.
    ``publish_state(stamp_ns, state, applied_v)`` and ``publish_event(event)`` publish; they
    are called without the lock. ``clock`` and ``sleep`` are the wall clock and its sleep
    (time.monotonic and time.sleep on the robot). The log lines go to ``logic.log``.
    """

    def __init__(self, logic: BridgeLogic, lock: threading.Lock, ros_clock: RosClock,
                 publish_state: Callable[[int, np.ndarray, float], None],
                 publish_event: Callable[[EpisodeEvent], None], *,
                 diagnostics_period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.logic = logic
        self.lock = lock
        self.ros_clock = ros_clock
        self.publish_state = publish_state
        self.publish_event = publish_event
        self.diagnostics_period_s = diagnostics_period_s
        self.clock = clock
        self.sleep = sleep
        self.simulated = logic.simulated
        period_s = logic.task.period_s
        self.schedule = SimSchedule(period_s, clock, sleep)
        self.states_dropped_waiting = 0        # serial: read before the first tick, dropped
        self.tick_error = ""                   # why the tick thread died ("" = it did not)
        self.jitter = TickJitter(period_s)
        self.work_ms = Rolling()               # wake -> joint state published
        self.rx_to_publish_ms = Rolling()      # serial: State bytes read -> published
        self._percentiles: dict | None = None  # serial: refreshed by the tick thread
        self._percentiles_at = 0.0

    # ---------------------------------------------------------------- the thread

    def run(self, stop: threading.Event, wait_for_subscribers: int = 0,
            subscribers: Callable[[], int] = lambda: 0) -> None:
        """Tick until ``stop`` is set; ``subscribers()`` counts the joint states' subscribers
        the first tick waits for (``wait_for_subscribers`` of them, module doc)."""
        if wait_for_subscribers:
            self.wait_for_subscribers(stop, wait_for_subscribers, subscribers)
        self.schedule.start()
        while not stop.is_set():
            if self.simulated:
                wake_s, slot_s = self.schedule.wait()
                self.jitter.tick(wake_s)
                self.tick_once(0.0, wake_s, slot_s)
            else:
                self.tick_once(SERIAL_READ_TIMEOUT_S, None)

    def wait_for_subscribers(self, stop: threading.Event, wanted: int,
                             subscribers: Callable[[], int]) -> None:
        """Hold the first tick until ``wanted`` subscribers matched, SUBSCRIBERS_SETTLE_S
        ago; then the twin's first episode starts (now, not at construction)."""
        self.logic.log.info(f"waiting for {wanted} subscribers of {JOINT_STATES}")
        until_s = None
        while not stop.is_set():
            if until_s is None and subscribers() >= wanted:
                until_s = self.clock() + SUBSCRIBERS_SETTLE_S
            if until_s is not None and self.clock() >= until_s:
                break
            self.idle_wait(IDLE_POLL_S)
        if self.simulated:
            with self.lock:
                self.logic.restart_backend()

    def idle_wait(self, duration_s: float) -> None:
        """Wait before the first tick. A device streams meanwhile: its States are read and
        dropped (the motor is at 0 V), else the first ticks would replay a backlog of old
        States the port buffered (or lost when its buffer filled)."""
        if self.simulated:
            self.sleep(duration_s)
            return
        deadline = self.clock() + duration_s
        while (left_s := deadline - self.clock()) > 0:
            with self.lock:
                sample = self.logic.backend.read(left_s)
            self.states_dropped_waiting += sample is not None

    def tick_once(self, timeout_s: float, wake_s: float | None,
                  slot_s: float | None = None) -> None:
        """One tick (BridgeLogic's module doc). Sim: ``wake_s`` is when the thread woke,
        ``slot_s`` the tick's slot in the schedule (default: the wake), which stamps the
        state. Serial: ``wake_s`` is None, and the device's clock stamps it."""
        logic = self.logic
        with self.lock:
            if logic.begin_tick():   # between episodes: follow NTP
                self.ros_clock.refresh()
        if wake_s is not None:
            with self.lock:          # sim: the twin steps under the lock (module doc)
                sample = logic.read(timeout_s)
        else:
            sample = logic.read(timeout_s)
        if sample is None:
            return
        if wake_s is None:   # serial: the device's clock, mapped onto host time
            measured_s = sample.stamp_s
            self.jitter.tick(sample.host_time_s)
        else:   # sim: the tick's slot, when the twin "measured"
            measured_s = wake_s if slot_s is None else slot_s
        stamp_ns = self.ros_clock.stamp_ns(measured_s)
        with self.lock:
            outcome = logic.on_sample(sample, stamp_ns)
        if outcome.start is not None:
            self.publish_event(outcome.start)
        self.publish_state(stamp_ns, sample.state, outcome.applied_v)
        if wake_s is None:
            self.rx_to_publish_ms.add((self.clock() - sample.host_time_s) * 1e3)
        if outcome.keep_alive:
            with self.lock:                 # a command may have arrived meanwhile: it wins
                logic.keep_alive(outcome.voltage_v)
        if outcome.end is not None:
            self.publish_event(outcome.end)
        if wake_s is not None:
            self.work_ms.add((self.clock() - wake_s) * 1e3)
        if wake_s is None and sample.host_time_s - self._percentiles_at >= \
                self.diagnostics_period_s:   # now, with the next State ~dt away
            self._percentiles_at = sample.host_time_s
            self._percentiles = self.percentiles()

    def fail(self, err: BaseException) -> None:
        """The thread died of ``err``: keep why (``tick_error``) and command 0 V."""
        self.tick_error = f"{type(err).__name__}: {err}"
        self.zero()

    def zero(self) -> None:
        """0 V now, whatever the phase; best effort on a failing device."""
        try:
            with self.lock:
                self.logic.zero()
        except Exception:  # noqa: BLE001 - the device may be what failed
            pass

    def end_running_episode(self, why: str) -> None:
        """Publish the running episode's end record (truncated) at its newest state
        (BridgeLogic.end_running_episode), if one is running."""
        with self.lock:
            event = self.logic.end_running_episode(why)
        if event is not None:
            self.publish_event(event)

    # ---------------------------------------------------------------- reporting

    def percentiles(self) -> dict[str, float]:
        """The rolling statistics: milliseconds of GIL over windows of thousands of ticks,
        which is why the serial tick thread refreshes them in its own idle time."""
        dev = self.jitter.deviation_s
        values = {"jitter_ms_p50": dev.percentile(50) * 1e3,
                  "jitter_ms_p99": dev.percentile(99) * 1e3, "jitter_ms_max": dev.max() * 1e3,
                  "tick_work_ms_p99": self.work_ms.percentile(99)}
        if not self.simulated:
            values["serial_rx_to_publish_ms_p50"] = self.rx_to_publish_ms.percentile(50)
            values["serial_rx_to_publish_ms_p99"] = self.rx_to_publish_ms.percentile(99)
            values["serial_rx_to_publish_ms_max"] = self.rx_to_publish_ms.max()
        return values

    def values(self, fresh: bool = True, realtime: bool = False) -> dict[str, Any]:
        """Everything /diagnostics and the SUMMARY report; ``fresh=False`` takes the
        percentiles the tick thread computed last (serial) instead of computing them.
        ``realtime``: whether the node's threads got their real-time priority."""
        logic = self.logic
        safety = logic.safety
        values = {"backend": "sim" if self.simulated else "serial", "ticks": logic.ticks,
                  "phase": logic.phase, "realtime": realtime,
                  "episode": logic.episode, "episodes_done": logic.episodes_done,
                  "last_return": logic.last_return,
                  **(self.percentiles() if fresh or self._percentiles is None
                     else self._percentiles),
                  "overruns": self.jitter.overruns,
                  "commands_received": logic.commands_received,
                  "commands_ignored": logic.commands_ignored,
                  "stale_ticks": logic.stale_ticks,
                  "read_timeouts": logic.read_timeouts,
                  "states_dropped_waiting": self.states_dropped_waiting,
                  "schedule_restarts": self.schedule.restarts,
                  "tick_error": self.tick_error or "none",
                  "safety_tripped": safety.tripped or "none"}
        for name, count in sorted(safety.trips.items()):
            values[f"trips_{name}"] = count
        if not self.simulated:
            values.update(serial_values(logic.backend.diagnostics()))
        return values
