"""bridge: the pendulum (``backend: sim``, the twin; ``serial``, the robot) on the ROS graph.

What each tick decides (the SafetyLayer, homing, the episodes, the voltage written) is
``rthcp_core.graph.bridge_logic.BridgeLogic``; this node times the ticks, stamps each state onto
ROS time and publishes. Every tick one state is read and published on /furuta/joint_states
(effort = the voltage held during the tick that just ended), and the voltage the safety layer
allows is written. /furuta/command is written to the device on arrival (a command computed
from state k is held from then until the next, the time model of the delay-MDP runner).
Safety: clamp/refuse beyond V_max, rotor or velocity limit -> 0 V and the episode
terminates, no command for more than ``safety.command_timeout_ticks`` -> 0 V. A
tick that raises (a fatal DeviceError: firmware of another protocol version) -> 0 V,
/diagnostics at ERROR with the error (``tick_error``), and the node ends with exit status 1.

Ticks: ``sim`` steps the twin from a dedicated thread on a wall-clock schedule
(time.monotonic, sleep until the next period; rclpy timers jitter by milliseconds under
load). Each sim state is stamped with its slot in that schedule; a thread that woke late
runs the slots it missed at once, so the executor and planner, which count ticks from
stamps, see one state per slot. A stall beyond SIM_CATCH_UP_S restarts the schedule
instead (``schedule_restarts``): the twin waits, and the stamps show the ticks skipped.
``serial`` is paced by the device's stream, and its joint states are stamped with
the device's measurement time mapped onto ROS time (backends.DeviceClock), not with the
moment they happened to arrive. On a tick that keeps the voltage the device already holds,
the joint state is published before that keep-alive write goes out; a changed voltage (a
trip, a timeout) is written first. /diagnostics carries the serial link's counters
(``serial_*``: sequence gaps, missed ticks, outages) and ``serial_rx_to_publish_ms_*``,
the host's part of the serial path (State bytes read -> joint state published).

Episodes: published on /rthcp/episode; one ends on a safety trip, the task's termination,
its step limit or a /furuta/reset call; the next starts after the reset (the twin restarts
at rest; the robot runs HomingRoutine). A reset call while a reset is under way is ignored.
Stopping the node (SIGINT, SIGTERM, a dead tick thread) ends the running episode with a
truncated end record at its newest state.

Threads: ``_lock`` serialises every call into BridgeLogic: the executor thread's command and
reset callbacks, and the tick thread's steps of a tick (a serial read is made without it:
it blocks, and SerialBackend is thread-safe). The lock is released while publishing.
"""
from __future__ import annotations

import json
import sys
import threading
import time

from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from rthcp_core.storage.cdr import JointStateFrame
from rthcp_core.graph.bridge_logic import BridgeLogic
from rthcp_core.config import ConfigError, SafetyConfig, SerialConfig
from rthcp_core.graph.diagnostics import Rolling, TickJitter
from rthcp_core.messages import JOINT_NAMES, EpisodeEvent, joint_state_fields
from rthcp_core.graph.node_params import BridgeParams
from rthcp_core.system.task import episode_seed
from rthcp_ros import common

SUMMARY = "bridge: the Furuta pendulum (twin or robot) behind SafetyLayer, 50 Hz joint states."
RUN_SECTIONS = ["seed", "task", "physics", "twin"]
#: sim: a tick thread up to this late runs the missed slots at once (a short burst the
#: executor and planner absorb); later, the schedule starts over and the twin waits
SIM_CATCH_UP_S = 0.1
EXTRA_SECTIONS = {"safety": SafetyConfig, "serial": SerialConfig}


class BridgeNode(Node):
    def __init__(self) -> None:
        super().__init__("bridge")
        self.params, self.run, extras = common.declare_node_parameters(
            self, BridgeParams, RUN_SECTIONS, EXTRA_SECTIONS)
        self.safety_config: SafetyConfig = extras["safety"]
        self.task = self.run.task
        self.period_s = self.task.period_s
        sim = self.params.backend == "sim"
        if sim:
            from rthcp_core.hardware.backends import SimBackend
            from rthcp_core.system.twin import make_env
            backend = SimBackend(env=make_env(self.run), seed=episode_seed(self.run.seed, 0))
        else:
            from rthcp_core.hardware.backends import SerialBackend
            if extras["serial"].period_s != self.period_s:
                # the device ticks at serial.period_s; everything downstream counts task ticks
                raise ConfigError(f"serial.period_s = {extras['serial'].period_s!r}: must equal "
                                  f"task.period_s ({self.period_s}), the control period")
            backend = SerialBackend(extras["serial"], self.safety_config.max_voltage_v,
                                    velocity_estimate=self.task.velocity_estimate,
                                    params=self.run.physics)
        # refuses inconsistent limits (ConfigError) before the device is opened
        self.logic = BridgeLogic(backend, self.task, self.safety_config, simulated=sim,
                                 run_seed=self.run.seed, auto_reset=self.params.auto_reset,
                                 max_episodes=self.params.max_episodes,
                                 eval_every=self.params.eval_every, logger=self.get_logger())
        self.safety = self.logic.safety
        try:
            self.logic.backend.open()
        except Exception as err:  # noqa: BLE001 - DeviceError, OSError: say which device
            where = (f"serial.port = {extras['serial'].port!r}" if self.params.backend == "serial"
                     else f"backend = {self.params.backend!r}")
            raise common.StartupError(f"the device at {where} did not start: "
                                      f"{type(err).__name__}: {err}") from None

        self._lock = threading.Lock()          # held around every call into self.logic
        self._stop = threading.Event()
        self.states_dropped_waiting = 0        # serial: read before the first tick, dropped
        self.schedule_restarts = 0             # sim: stalled past SIM_CATCH_UP_S
        self.tick_error = ""                   # why the tick thread died ("" = it did not)
        self.jitter = TickJitter(self.period_s)
        self.work_ms = Rolling()               # wake -> joint state published
        self.rx_to_publish_ms = Rolling()      # serial: State bytes read -> published
        self._percentiles: dict | None = None  # serial: refreshed by the tick thread
        self._state_frame = JointStateFrame(JOINT_NAMES)
        self._percentiles_at = 0.0
        self._ros_minus_monotonic_ns = self._clock_offset_ns()

        self.state_pub = self.create_publisher(JointState, common.JOINT_STATES,
                                               common.JOINT_STATES_QOS)
        self.episode_pub = self.create_publisher(String, common.EPISODE, common.EPISODE_QOS)
        self.create_subscription(Float64MultiArray, common.COMMAND, self.on_command,
                                 common.COMMAND_QOS)
        self.create_service(Trigger, common.RESET_SERVICE, self.on_reset)
        self.diagnostics = common.Diagnostics(self, self.params.diagnostics_period_s,
                                              self.collect)
        sys.setswitchinterval(0.0005)   # the tick thread must get the GIL back quickly
        # the executor thread (this one) and the tick thread inherit it
        self.realtime = common.set_realtime(self, self.params.realtime_priority)
        self._thread = common.start_worker(self, self._loop, "bridge-tick")
        self.get_logger().info(f"bridge ready: backend {self.params.backend}, dt "
                               f"{self.period_s} s, V_max {self.safety_config.max_voltage_v} V")

    def _clock_offset_ns(self) -> int:
        """ROS time - time.monotonic in ns, from the tightest of a few paired readings."""
        best = None
        for _ in range(5):
            before = time.monotonic_ns()
            ros_ns = common.now_ns(self)
            after = time.monotonic_ns()
            if best is None or after - before < best[0]:
                best = (after - before, ros_ns - (before + after) // 2)
        return best[1]

    # ---------------------------------------------------------------- callbacks

    def on_command(self, msg: Float64MultiArray) -> None:
        if len(msg.data) != 1:
            self.get_logger().warning(f"refused command with {len(msg.data)} elements "
                                      "(expected 1, volts)", throttle_duration_sec=1.0)
            return
        with self._lock:
            self.logic.command(float(msg.data[0]))

    def on_reset(self, request, response):
        """BridgeLogic.request_reset: ends the running episode, starts the next when idle,
        ignored while a reset is under way."""
        with self._lock:
            reply = self.logic.request_reset()
        response.success = True
        response.message = reply.message
        if not reply.accepted:
            self.get_logger().info(f"/furuta/reset {response.message}")
        return response

    # ---------------------------------------------------------------- tick thread

    def _loop(self) -> None:
        """The tick thread (common.start_worker): on any error the motor gets 0 V, /diagnostics
        says ERROR with the error, and the exception ends the node (status 1)."""
        try:
            self._run_ticks()
        except Exception as err:  # noqa: BLE001 - the motor must see 0 V, then the node ends
            self.tick_error = f"{type(err).__name__}: {err}"
            self._zero()
            try:     # now: the node ends before its diagnostics timer would fire again
                self.diagnostics.publish()
            except Exception:  # noqa: BLE001 - the original error matters more
                pass
            raise

    def _run_ticks(self) -> None:
        sim = self.params.backend == "sim"
        wanted = self.params.wait_for_subscribers
        if wanted:
            self.get_logger().info(f"waiting for {wanted} subscribers of {common.JOINT_STATES}")
            until_s = None
            while not self._stop.is_set():
                if until_s is None and self.state_pub.get_subscription_count() >= wanted:
                    # discovery is mutual, and the subscribers' own topics (a planner's
                    # plans to the recorder) match meanwhile: 0.5 s lost the first plans
                    # of a run to the recorder on a slow VM
                    until_s = time.monotonic() + 1.0
                if until_s is not None and time.monotonic() >= until_s:
                    break
                self._idle_wait(0.05)
            if sim:           # the twin's episode starts now, not at construction
                with self._lock:
                    self.logic.restart_backend()
        next_s = time.monotonic()
        while not self._stop.is_set():
            if sim:
                delay = next_s - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                wake = time.monotonic()
                # a little late: the slots missed run at once; stalled: start over
                if wake - next_s > SIM_CATCH_UP_S:
                    next_s = wake
                    self.schedule_restarts += 1
                slot_s = next_s
                next_s += self.period_s
                self.jitter.tick(wake)
                self._tick_once(0.0, wake, slot_s)
            else:
                self._tick_once(0.1, None)

    def _idle_wait(self, duration_s: float) -> None:
        """Wait before the first tick. A device streams meanwhile: its States are read and
        dropped (the motor is at 0 V), else the first ticks would replay a backlog of old
        States the port buffered (or lost when its buffer filled)."""
        if self.params.backend == "sim":
            time.sleep(duration_s)
            return
        deadline = time.monotonic() + duration_s
        while (left_s := deadline - time.monotonic()) > 0:
            with self._lock:
                sample = self.logic.backend.read(left_s)
            self.states_dropped_waiting += sample is not None

    def _tick_once(self, timeout_s: float, wake_s: float | None,
                   slot_s: float | None = None) -> None:
        """One tick (BridgeLogic's module doc). Sim: ``wake_s`` is when the thread woke,
        ``slot_s`` the tick's slot in the 50 Hz schedule (default: the wake), which stamps
        the state."""
        logic = self.logic
        with self._lock:
            if logic.begin_tick():   # between episodes: follow NTP
                self._ros_minus_monotonic_ns = self._clock_offset_ns()
        if wake_s is not None:
            # sim: read() steps the twin with the voltage written last; a command arriving
            # during the step (it runs outside the lock otherwise) must not be published as
            # the voltage of the step it missed
            with self._lock:
                sample = logic.read(timeout_s)
        else:
            sample = logic.read(timeout_s)
        if sample is None:
            return
        if wake_s is None:   # serial: the device's clock, mapped onto host time
            measured_s = sample.stamp_s
            self.jitter.tick(sample.host_time_s)
        else:   # sim: the tick's slot, when the twin "measured" (module doc)
            measured_s = wake_s if slot_s is None else slot_s
        stamp_ns = int(measured_s * 1e9) + self._ros_minus_monotonic_ns   # onto ROS time
        with self._lock:
            outcome = logic.on_sample(sample, stamp_ns)
        if outcome.start is not None:
            self._publish_event(outcome.start)
        self._publish_state(stamp_ns, sample.state, outcome.applied_v)
        if wake_s is None:
            self.rx_to_publish_ms.add((time.monotonic() - sample.host_time_s) * 1e3)
        if outcome.keep_alive:
            with self._lock:                # a command may have arrived meanwhile: it wins
                logic.keep_alive(outcome.voltage_v)
        if outcome.end is not None:
            self._publish_event(outcome.end)
        if wake_s is not None:
            self.work_ms.add((time.monotonic() - wake_s) * 1e3)
        if wake_s is None and sample.host_time_s - self._percentiles_at >= \
                self.params.diagnostics_period_s:   # now, with the next State ~dt away
            self._percentiles_at = sample.host_time_s
            self._percentiles = self.percentiles()

    def _publish_state(self, stamp_ns: int, state, applied_v: float) -> None:
        """One JointState, published as CDR bytes packed in place (bag.JointStateFrame):
        rclpy's conversion of a message object costs more than the publish itself."""
        _, position, velocity, effort = joint_state_fields(state, applied_v)
        self.state_pub.publish(self._state_frame.pack(stamp_ns, position, velocity, effort))

    def _publish_event(self, event: EpisodeEvent) -> None:
        self.episode_pub.publish(String(data=event.to_json()))

    def _end_running_episode(self, why: str) -> None:
        """Publish the running episode's end record (truncated) at its newest state
        (BridgeLogic.end_running_episode), if one is running."""
        with self._lock:
            event = self.logic.end_running_episode(why)
        if event is not None:
            self._publish_event(event)

    def _zero(self) -> None:
        try:
            with self._lock:
                self.logic.zero()
        except Exception:  # noqa: BLE001 - best effort on a failing device
            pass

    # ---------------------------------------------------------------- reporting

    def percentiles(self) -> dict:
        """The rolling statistics: milliseconds of GIL over windows of thousands of ticks,
        which is why the serial tick thread refreshes them in its own idle time."""
        dev = self.jitter.deviation_s
        values = {"jitter_ms_p50": dev.percentile(50) * 1e3,
                  "jitter_ms_p99": dev.percentile(99) * 1e3, "jitter_ms_max": dev.max() * 1e3,
                  "tick_work_ms_p99": self.work_ms.percentile(99)}
        if self.params.backend == "serial":
            values["serial_rx_to_publish_ms_p50"] = self.rx_to_publish_ms.percentile(50)
            values["serial_rx_to_publish_ms_p99"] = self.rx_to_publish_ms.percentile(99)
            values["serial_rx_to_publish_ms_max"] = self.rx_to_publish_ms.max()
        return values

    def values(self, fresh: bool = True) -> dict:
        """Everything /diagnostics and the SUMMARY report; ``fresh=False`` takes the
        percentiles the tick thread computed last (serial) instead of computing them."""
        logic = self.logic
        values = {"backend": self.params.backend, "ticks": logic.ticks, "phase": logic.phase,
                  "realtime": self.realtime,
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
                  "schedule_restarts": self.schedule_restarts,
                  "tick_error": self.tick_error or "none",
                  "safety_tripped": self.safety.tripped or "none"}
        for name, count in sorted(self.safety.trips.items()):
            values[f"trips_{name}"] = count
        if self.params.backend == "serial":
            values.update(self.serial_values())
        return values

    #: SerialBackend.diagnostics() keys reported as ``serial_<key>``
    SERIAL_KEYS = ("phase", "connected", "firmware", "states", "pending", "seq_gaps",
                   "missed_ticks", "outage_missed_ticks", "seq_resets", "duplicate_states",
                   "outages", "stalls", "stall_recoveries", "reconnect_attempts", "reconnects",
                   "device_restarts", "late_hellos", "commands", "writes_dropped",
                   "watchdog_states", "states_before_handshake", "unexpected_messages",
                   "polled_reads", "outage_s_current", "outage_s_total", "outage_cause",
                   "last_error", "last_fault")

    def serial_values(self) -> dict:
        diag = self.logic.backend.diagnostics()
        values = {f"serial_{key}": diag[key] for key in self.SERIAL_KEYS}
        values["serial_parser_errors"] = diag["parser"]["errors"]
        return values

    def collect(self):
        values = self.values(fresh=self.params.backend != "serial")
        if self.tick_error:       # no more joint states: whatever the phase says
            return (common.Diagnostics.ERROR, f"tick thread failed: {self.tick_error}",
                    values)
        if self.params.backend == "serial" and not values["serial_connected"]:
            return (common.Diagnostics.WARN, f"serial link {values['serial_phase']}: "
                    f"{values['serial_outage_cause'] or values['serial_last_error']}", values)
        if self.safety.tripped:
            return common.Diagnostics.WARN, f"safety trip: {self.safety.tripped}", values
        return common.Diagnostics.OK, f"{self.logic.phase} {self.logic.episode}", values

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        try:
            self.logic.backend.close()   # 0 V first, then release
        finally:
            self._end_running_episode("bridge stopped")
        # reliable delivery of the last states and records before the writers go away
        for publisher in (self.state_pub, self.episode_pub):
            publisher.wait_for_all_acked(Duration(seconds=1.0))
        print("SUMMARY " + json.dumps({"node": "bridge", **self.values(),
                                       "trips": dict(self.safety.trips)}), flush=True)


def main(argv: list[str] | None = None) -> int:
    return common.run_node("bridge", SUMMARY, BridgeParams, RUN_SECTIONS, BridgeNode, argv,
                           extra_sections=EXTRA_SECTIONS)


if __name__ == "__main__":
    sys.exit(main())
