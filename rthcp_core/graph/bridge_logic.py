"""What the bridge decides each tick, without ROS: the voltage the motor gets and the episodes.

``BridgeLogic`` owns the backend, the one ``SafetyLayer`` and the ``HomingRoutine``, and the
episode state machine; ``bridge_clock.BridgeTicker`` times the ticks and stamps the states
onto ROS time, and ``rthcp_ros.bridge_node`` publishes what this returns, so the unit tests
run the code the robot runs. ``make_backend`` builds the backend the parameters name.

A tick, in the order BridgeTicker runs it::

    begin_tick()          a pending reset starts: 0 V, the backend resets (sim) or homes
    read(timeout_s)       the next state (sim: steps the twin with the voltage written last)
    on_sample(sample, stamp_ns) -> TickOutcome
                          safety check, episode bookkeeping, homing, and the voltage to hold:
                          a change (a trip, a timeout, homing) is written at once
    ...                   the ticker publishes outcome.start, the state, then
    keep_alive(voltage)   a device's unchanged voltage is written again (after the publish:
                          the joint state need not wait for a write that changes nothing)
    ...                   and outcome.end

Phases: ``start`` (the next state begins an episode), ``episode``, ``reset`` (the next tick
resets), ``homing`` (the robot returns to its start; then ``start``) and ``idle`` (episodes
are over until a reset request). An episode ends on a safety trip or the task's termination
(terminated), at ``task.episode_steps`` (a time limit), or at a reset request (truncated);
the next one starts after the reset when ``auto_reset`` and ``max_episodes`` allow, else the
bridge goes idle. A state's reward is ``reward(state, a)``, a = the voltage held during the
tick that led to it / ``task.max_voltage_v``: what the learner computes from the joint states.

Voltages: a command (``command``) is applied only during an episode, through
``SafetyLayer.filter_command`` (over-voltage refused or clamped, 0 V while a trip is latched);
each tick writes ``SafetyLayer.output`` (0 V on a trip and when the newest command is older
than ``safety.command_timeout_ticks`` device ticks); while homing the PD's voltage goes through
the same layer. The tick an episode ends writes 0 V: the task's termination comes before the
safety trip (``check_rotor_limits``), and the policy's last command must not go on driving the
rotor outwards past it. Between episodes no command reaches the motor.

Threads: this class takes no lock. Its caller serialises every call, except ``read`` on a
device backend (SerialBackend is thread-safe, and its read blocks for up to ``timeout_s``).
The bridge holds one lock around each call (bridge_clock's module doc): ``command`` and
``request_reset`` run in the node's executor thread, the tick in BridgeTicker's thread. A sim
``read`` is made with the lock held, so a command arriving while the twin steps cannot be
published as the voltage of that step.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rthcp_core.config import ConfigError, RunConfig, SafetyConfig, SerialConfig, TaskConfig
from rthcp_core.graph.safety import HomingRoutine, SafetyLayer
from rthcp_core.hardware.backend import Backend, Sample, SimBackend
from rthcp_core.messages import EpisodeEvent
from rthcp_core.system import task as task_fn

PHASES = ("start", "episode", "reset", "homing", "idle")
#: TickOutcome.reason on the tick an episode ended without a trip: its command is dropped
EPISODE_ENDED = "episode_ended"


def check_rotor_limits(task: TaskConfig, safety: SafetyConfig) -> None:
    """The safety trip is the hardware's backstop: it must not end episodes before the task's
    own termination (|theta| = arccos(rotor_limit_cos)), which the planner's model and the
    headless twin use. A lower limit would make the robot's episodes shorter than the ones the
    learner optimises."""
    limit_rad = math.acos(task.rotor_limit_cos)
    if safety.rotor_limit_rad < limit_rad:
        raise ConfigError(
            f"safety.rotor_limit_rad = {safety.rotor_limit_rad!r}: must be >= the task's rotor "
            f"limit arccos(task.rotor_limit_cos = {task.rotor_limit_cos!r}) = {limit_rad:.4f} "
            "rad, else a safety trip ends episodes before the task's own termination")


def make_backend(kind: str, run: RunConfig, safety: SafetyConfig,
                 serial: SerialConfig) -> Backend:
    """The bridge's backend, not yet opened: ``"sim"``, the run's twin (seeded as episode 0),
    or ``"serial"``, the robot on ``serial.port``. The device ticks at ``serial.period_s``
    and everything downstream counts task ticks, so the two periods must be equal."""
    if kind == "sim":
        from rthcp_core.system.twin import make_env
        return SimBackend(env=make_env(run), seed=task_fn.episode_seed(run.seed, 0))
    if kind != "serial":
        raise ConfigError(f"backend = {kind!r}: must be 'sim' or 'serial'")
    from rthcp_core.hardware.serial_backend import SerialBackend
    if serial.period_s != run.task.period_s:
        raise ConfigError(f"serial.period_s = {serial.period_s!r}: must equal "
                          f"task.period_s ({run.task.period_s}), the control period")
    return SerialBackend(serial, safety.max_voltage_v,
                         velocity_estimate=run.task.velocity_estimate, params=run.physics)


class ResetReply(NamedTuple):
    accepted: bool
    message: str


@dataclass(frozen=True)
class TickOutcome:
    """What one state made the bridge do, for the node to publish."""

    sample: Sample
    applied_v: float              # held during the tick that led to this state (its effort)
    trip: str | None              # the latched safety trip, if any (the episode has ended)
    voltage_v: float              # what the backend holds from this tick on
    reason: str | None            # why voltage_v is not the held command (SafetyLayer.output)
    keep_alive: bool              # unchanged on a device: write it again after publishing
    start: EpisodeEvent | None    # publish before the state
    end: EpisodeEvent | None      # publish after the state

    @property
    def state(self) -> np.ndarray:
        return self.sample.state


class BridgeLogic:
    """The bridge's safety, homing and episode state machine around one backend (module doc).

    ``simulated``: the backend is the twin, stepped by ``read`` (a state's effort is the
    voltage it was stepped with; nothing needs keeping alive); otherwise a device streaming on
    its own clock (the effort is the device's report of the previous tick, and an unchanged
    voltage is written again each tick for the firmware's watchdog). A device starts with a
    reset (homing); the twin starts its first episode at the first state. ``logger``: any
    object with ``info`` and ``warning`` (a logging.Logger, an rclpy node's logger).
    """

    def __init__(self, backend: Backend, task: TaskConfig, safety: SafetyConfig, *,
                 simulated: bool, run_seed: int = 0, auto_reset: bool = True,
                 max_episodes: int = 0, eval_every: int = 0,
                 logger=None):
        check_rotor_limits(task, safety)
        self.log = logger if logger is not None else logging.getLogger(__name__)
        if safety.max_voltage_v < task.max_voltage_v:
            self.log.warning(f"safety.max_voltage_v {safety.max_voltage_v} V is below "
                             f"task.max_voltage_v {task.max_voltage_v} V: larger commands "
                             "are refused")
        self.backend = backend
        self.task = task
        self.simulated = simulated
        self.run_seed = run_seed
        self.auto_reset = auto_reset
        self.max_episodes = max_episodes
        self.eval_every = eval_every
        self.safety = SafetyLayer(safety)
        self.homing = HomingRoutine(safety, task.period_s)
        self.phase = "start" if simulated else "reset"
        self.ticks = 0                         # states processed (= joint states published)
        self.episode = 0                       # current (or next) episode number
        self.episodes_done = 0
        self.episode_tick = 0
        self.episode_return = 0.0
        self.last_return = float("nan")
        self.commands_received = 0
        self.commands_ignored = 0              # arrived outside an episode (homing, reset)
        self.stale_ticks = 0                   # episode ticks stepped without a new command
        self.read_timeouts = 0
        self.written_v = 0.0                   # voltage the backend holds right now
        self._stepped_v = 0.0                  # sim: the voltage the last read stepped with
        self._previous_applied_v = 0.0         # device: its report of the previous tick
        self._device_tick = 0                  # seq of the newest state
        self._fresh_command = False
        self._reset_requested = False
        self._last_tick, self._last_stamp_ns = 0, 0   # newest episode state

    def episode_seed(self, episode: int) -> int:
        return task_fn.episode_seed(self.run_seed, episode)

    def is_evaluation(self, episode: int) -> bool:
        return self.eval_every > 0 and (episode + 1) % self.eval_every == 0

    # ------------------------------------------------------------ from other threads

    def command(self, voltage_v: float) -> tuple[float, str | None] | None:
        """Apply a command now (it is held until the next): the voltage written and why it
        differs from the command; None when no episode is running (ignored)."""
        self.commands_received += 1
        if self.phase != "episode":
            self.commands_ignored += 1
            return None
        applied = self.safety.filter_command(float(voltage_v), self._device_tick)
        self.backend.write(applied[0])
        self.written_v = applied[0]
        self._fresh_command = True
        return applied

    def request_reset(self) -> ResetReply:
        """Ends the running episode at the next tick, or starts the next one when idle. While
        a reset is under way (reset, homing, start) it is ignored: kept, it would end the next
        episode at its first tick."""
        phase, episode = self.phase, self.episode
        if phase == "episode":
            self._reset_requested = True
            return ResetReply(True, f"episode {episode} ends at the next tick, then reset")
        if phase == "idle":
            self._reset_requested = True
            return ResetReply(True, f"reset now, then episode {episode} starts")
        return ResetReply(False, f"ignored: a reset is already under way (phase {phase}); "
                                 f"episode {episode} starts when it is done")

    # ------------------------------------------------------------ the tick

    def begin_tick(self) -> bool:
        """Start a pending reset: 0 V, then the backend resets to the next episode's seed (the
        twin, at rest: the episode starts at the next state) or the robot homes. True when a
        reset began."""
        if not (self.phase == "reset" or (self._reset_requested and self.phase == "idle")):
            return False
        self._reset_requested = False
        self.safety.clear_command()
        self.backend.write(0.0)
        self.written_v = 0.0
        if self.backend.reset(self.episode_seed(self.episode)):
            self.phase = "start"
        else:
            self.homing.reset()
            self.phase = "homing"
        return True

    def restart_backend(self) -> None:
        """Reset the backend to the current episode's seed, phase unchanged: the twin's first
        episode starts when the ticks do, not when it was constructed."""
        self.backend.reset(self.episode_seed(self.episode))

    def read(self, timeout_s: float) -> Sample | None:
        """The next state, None (counted in ``read_timeouts``) if none came within timeout_s."""
        sample = self.backend.read(timeout_s)
        if sample is None:
            self.read_timeouts += 1
            return None
        if self.simulated:
            self._stepped_v = self.written_v
        return sample

    def on_sample(self, sample: Sample, stamp_ns: int) -> TickOutcome:
        """Everything one state decides; ``stamp_ns`` is the stamp it is published with."""
        if self.simulated:
            applied_v = self._stepped_v
        else:
            applied_v, self._previous_applied_v = (self._previous_applied_v,
                                                   sample.applied_voltage_v)
        self._device_tick = sample.seq
        if self.phase == "episode" and self.episode_tick >= 0:
            self.stale_ticks += not self._fresh_command
        self._fresh_command = False
        trip = self.safety.check_state(sample.angles_rad, sample.velocities_rad_s)
        start, end = self._advance_episode(sample.state, applied_v, trip, stamp_ns)
        if self.phase == "homing":
            step = self.homing.step(sample.angles_rad, sample.velocities_rad_s)
            self.safety.filter_command(step.voltage_v, sample.seq, homing=True)
            if step.done:
                if not self.homing.succeeded:
                    self.log.warning(f"homing ended with {step.phase}")
                self.phase = "start"
        voltage_v, reason = self.safety.output(sample.seq)
        if end is not None:              # the command was dropped (clear_command)
            reason = trip if trip is not None else EPISODE_ENDED
        keep_alive = voltage_v == self.written_v and not self.simulated
        if not keep_alive:              # a change (trip, timeout, homing) goes out first
            self.backend.write(voltage_v)
            self.written_v = voltage_v
        return TickOutcome(sample, applied_v, trip, voltage_v, reason, keep_alive, start, end)

    def keep_alive(self, voltage_v: float) -> bool:
        """Write a device's unchanged voltage again, unless a command changed it since
        on_sample (the command wins). True when written."""
        if self.written_v != voltage_v:
            return False
        self.backend.write(voltage_v)
        return True

    def tick(self, timeout_s: float) -> TickOutcome | None:
        """One whole tick for a single-threaded caller (no lock, nothing published between
        the steps), each state stamped with its own ``stamp_s``: the node's order above."""
        self.begin_tick()
        sample = self.read(timeout_s)
        if sample is None:
            return None
        outcome = self.on_sample(sample, int(sample.stamp_s * 1e9))
        if outcome.keep_alive:
            self.keep_alive(outcome.voltage_v)
        return outcome

    def end_running_episode(self, why: str) -> EpisodeEvent | None:
        """The running episode's end record (truncated) at its newest state, when the bridge
        stops; None if none is running. Without it the learner would keep the episode open,
        and a restarted bridge numbers episodes from 0 again."""
        if self.phase != "episode" or self.episode_tick < 0:
            return None
        self.phase = "idle"
        event = EpisodeEvent("end", self.episode, self._last_tick, self._last_stamp_ns,
                             truncated=True, evaluation=self.is_evaluation(self.episode))
        self.log.info(f"episode {self.episode} cut short after {self.episode_tick} ticks "
                      f"({why}): end record published, truncated")
        return event

    def zero(self) -> None:
        """0 V now, whatever the phase (the tick thread failed)."""
        self.backend.write(0.0)
        self.written_v = 0.0

    # ------------------------------------------------------------ episodes

    def _advance_episode(self, state: np.ndarray, applied_v: float, trip: str | None,
                         stamp_ns: int) -> tuple[EpisodeEvent | None, EpisodeEvent | None]:
        """Episode bookkeeping for the state about to be published: its (start, end) records."""
        start = end = None
        tick = self.ticks
        self.ticks += 1
        if self.phase == "start":
            self.phase = "episode"
            self.episode_tick = -1
        if self.phase != "episode":
            return start, end
        self.episode_tick += 1
        evaluation = self.is_evaluation(self.episode)
        self._last_tick, self._last_stamp_ns = tick, stamp_ns   # for an end at shutdown
        if self.episode_tick == 0:
            self.episode_return = 0.0
            start = EpisodeEvent("start", self.episode, tick, stamp_ns, evaluation=evaluation)
        else:
            action = max(-1.0, min(1.0, applied_v / self.task.max_voltage_v))
            self.episode_return += float(task_fn.reward(state, action))
        terminated = trip is not None or bool(task_fn.terminated(state, self.task))
        if terminated or self.episode_tick >= self.task.episode_steps or self._reset_requested:
            cut_short = not terminated and self.episode_tick < self.task.episode_steps
            end = EpisodeEvent("end", self.episode, tick, stamp_ns, terminated=terminated,
                               evaluation=evaluation, truncated=cut_short)
            self.last_return = self.episode_return
            self.log.info(
                f"episode {self.episode} ({'eval' if evaluation else 'train'}) ended after "
                f"{self.episode_tick} ticks: return {self.episode_return:.1f}"
                + (f", terminated ({trip or 'rotor limit'})" if terminated else ""))
            self.safety.clear_command()        # 0 V from this tick on (module doc)
            self.episode += 1
            self.episodes_done += 1
            more = self.max_episodes == 0 or self.episodes_done < self.max_episodes
            self.phase = "reset" if self._reset_requested or (self.auto_reset and more) \
                else "idle"
        return start, end
