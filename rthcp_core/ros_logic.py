"""What the ROS nodes decide, without ROS: message checks, tick bookkeeping, node parameters.

The nodes in ``rthcp_ros`` only move messages; every rule they apply lives here so a unit test
reaches it without a DDS graph:

* ``joint_state_sample`` turns the fields of a ``sensor_msgs/JointState`` into a state, refusing
  wrong names, wrong lengths and non-finite values with the field named;
* ``plan_points`` / ``check_plan`` are the two ends of ``/rthcp/plan`` (a
  ``trajectory_msgs/JointTrajectory`` of voltages at ``time_from_start = (d + j) * dt``);
* ``StampTicks`` derives a node's tick from each state's ``header.stamp`` (an outage skips
  ticks) and maps a stamp back to its tick, which is how a plan (stamped with the state it was
  planned from) finds the ticks it is for; ``EpisodeStarts`` finds the tick an episode starts at;
* ``ExecutorLogic`` / ``PlannerLogic`` are the executor and the planner's bookkeeping;
* ``TransitionBuilder`` cuts recorded joint states into transitions at the episode records, so no
  transition is ever stitched across a reset;
* the node parameter dataclasses and ``parameter_table`` / ``describe_fields`` back the
  parameter declaration and ``--help`` of every node (descriptions are the field comments).
"""
from __future__ import annotations

import dataclasses
import inspect
import io
import math
import textwrap
import threading
import tokenize
import typing
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from rthcp_core import task as task_fn
from rthcp_core.action_buffer import ActionBuffer, SubmitResult
from rthcp_core.config import ConfigError, SafetyConfig, TaskConfig, _positive, _require
from rthcp_core.topics import MESSAGE_TYPES
from rthcp_core.validation import InvalidInput

JOINT_NAMES = ("rotor", "pendulum")
NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------- joint states

@dataclass(frozen=True)
class JointSample:
    """One validated JointState: s = (theta, alpha, theta_dot, alpha_dot) at ``stamp_ns``."""

    stamp_ns: int
    state: np.ndarray                 # [4] rad, rad, rad/s, rad/s
    applied_voltage_v: float | None   # rotor effort: voltage applied during the previous tick


def _field_array(field_name: str, values: Any, count: int, allow_empty: bool) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInput(f"JointState.{field_name} = {values!r}: not numbers") from None
    if allow_empty and array.size == 0:
        return array
    if array.size != count:
        raise InvalidInput(f"JointState.{field_name} has {array.size} entries: expected {count} "
                           f"(one per name)")
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise InvalidInput(f"JointState.{field_name}[{int(bad[0])}] = {float(array[bad[0]])!r}: "
                           "must be finite")
    return array


_SAFETY_DEFAULTS = SafetyConfig()
#: |value| beyond these is no measurement of this pendulum: 10x the bridge's trip limits
#: (SafetyConfig: 30 and 50 rad/s, 4 V) and a thousand turns of either angle (unwrapped).
#: A corrupt or foreign message that passes as finite float64 (1e20 or 1e39 rad/s) is
#: refused here, one sample, instead of turning the float32 model fit NaN or inf later.
#: In state order (theta, alpha, theta_dot, alpha_dot): one comparison per message.
STATE_BOUNDS = np.array([2000 * math.pi, 2000 * math.pi,
                         10 * _SAFETY_DEFAULTS.rotor_velocity_limit_rad_s,
                         10 * _SAFETY_DEFAULTS.pendulum_velocity_limit_rad_s])
EFFORT_BOUND_V = 10 * _SAFETY_DEFAULTS.max_voltage_v
_STATE_FIELDS = (("position", "rotor"), ("position", "pendulum"),
                 ("velocity", "rotor"), ("velocity", "pendulum"))


def _beyond(field_name: str, joint: str, value: float, bound: float) -> InvalidInput:
    return InvalidInput(f"JointState.{field_name} of {joint!r} = {value!r}: beyond "
                        f"+-{bound:g}, no measurement of this pendulum")


def joint_state_sample(stamp_ns: int, names: Sequence[str], position: Any, velocity: Any,
                       effort: Any = ()) -> JointSample:
    """Validate a JointState's fields; names may come in any order, but exactly rotor, pendulum.

    ``effort`` may be empty (a publisher that does not report voltages); then
    ``applied_voltage_v`` is None and the learner cannot use the sample as an action.
    Values beyond ``STATE_BOUNDS`` / ``EFFORT_BOUND_V`` (no measurement of this pendulum)
    are refused.
    """
    names = [str(n) for n in names]
    if sorted(names) != sorted(JOINT_NAMES):
        raise InvalidInput(f"JointState.name = {names!r}: expected exactly {list(JOINT_NAMES)}")
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)) or stamp_ns <= 0:
        raise InvalidInput(f"JointState.header.stamp = {stamp_ns!r} ns: must be a positive time")
    pos = _field_array("position", position, 2, allow_empty=False)
    vel = _field_array("velocity", velocity, 2, allow_empty=False)
    eff = _field_array("effort", effort, 2, allow_empty=True)
    order = [names.index(n) for n in JOINT_NAMES]
    state = np.array([pos[order[0]], pos[order[1]], vel[order[0]], vel[order[1]]])
    voltage = float(eff[order[0]]) if eff.size else None
    beyond = np.flatnonzero(np.abs(state) > STATE_BOUNDS)
    if beyond.size:
        i = int(beyond[0])
        raise _beyond(*_STATE_FIELDS[i], float(state[i]), float(STATE_BOUNDS[i]))
    if voltage is not None and abs(voltage) > EFFORT_BOUND_V:
        raise _beyond("effort", "rotor", voltage, EFFORT_BOUND_V)
    return JointSample(int(stamp_ns), state, voltage)


def joint_state_fields(state: Sequence[float], applied_voltage_v: float
                       ) -> tuple[list[str], list[float], list[float], list[float]]:
    """(name, position, velocity, effort) the bridge publishes for state s; pendulum effort 0."""
    s = [float(x) for x in state]
    return list(JOINT_NAMES), [s[0], s[1]], [s[2], s[3]], [float(applied_voltage_v), 0.0]


def stamp_to_ns(sec: int, nanosec: int) -> int:
    return int(sec) * NS_PER_S + int(nanosec)


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    return sec, nanosec


# --------------------------------------------------------------------------- plans

@dataclass(frozen=True)
class CheckedPlan:
    """A plan accepted by ``check_plan``: normalised actions for consecutive ticks."""

    offset_ticks: int          # actions[0] is for tick (tick of header.stamp) + offset_ticks
    actions: np.ndarray        # normalised, within [-1, 1]
    clamped: int               # efforts that were outside +-max_voltage_v and were clamped


def plan_points(actions: Sequence[float], delay_steps: int, period_s: float,
                max_voltage_v: float) -> list[tuple[float, float]]:
    """(time_from_start_s, effort_v) of each point of a plan decided at tick k.

    actions[j] is for tick k + d + j, so it is due (d + j) * dt after the state's stamp.
    """
    values = np.asarray(actions, dtype=float).reshape(-1)
    if values.size == 0:
        raise InvalidInput("plan has no actions")
    if not np.isfinite(values).all():
        raise InvalidInput(f"plan actions contain non-finite values: {values.tolist()}")
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, int) or delay_steps < 0:
        raise InvalidInput(f"delay_steps = {delay_steps!r}: must be an integer >= 0")
    return [((delay_steps + j) * period_s, float(max_voltage_v * a))
            for j, a in enumerate(values)]


def check_plan(times_from_start_s: Sequence[float], efforts: Sequence[Sequence[float]],
               period_s: float, max_voltage_v: float, out_of_bounds: str = "clamp"
               ) -> CheckedPlan:
    """Validate a received JointTrajectory (times of its points, their effort arrays).

    Refused (InvalidInput): no points; an effort that is not exactly one finite value;
    ``time_from_start`` negative, not increasing, off the tick grid or skipping a tick (the
    buffer stores one action per consecutive tick). An effort beyond +-max_voltage_v is clamped
    and counted, or refused when ``out_of_bounds == "refuse"``.
    """
    if out_of_bounds not in ("clamp", "refuse"):
        raise InvalidInput(f"out_of_bounds = {out_of_bounds!r}: must be 'clamp' or 'refuse'")
    times = [float(t) for t in times_from_start_s]
    if len(times) == 0:
        raise InvalidInput("plan has no points")
    if len(efforts) != len(times):
        raise InvalidInput(f"plan has {len(times)} times but {len(efforts)} efforts")
    tolerance = 0.25 * period_s
    ticks = []
    for j, t in enumerate(times):
        if not math.isfinite(t) or t < -tolerance:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: must be finite and >= 0")
        tick = round(t / period_s)
        if abs(t - tick * period_s) > tolerance:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: not on the "
                               f"{period_s} s tick grid")
        if j and t <= times[j - 1]:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: not increasing "
                               f"(points[{j - 1}] is at {times[j - 1]!r} s)")
        if j and tick != ticks[-1] + 1:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: skips ticks after "
                               f"{times[j - 1]!r} s (points must be one period apart)")
        ticks.append(tick)
    volts = np.empty(len(times))
    for j, effort in enumerate(efforts):
        values = list(effort)
        if len(values) != 1:
            raise InvalidInput(f"points[{j}].effort has {len(values)} values: expected 1 (V)")
        volts[j] = float(values[0])
        if not math.isfinite(volts[j]):
            raise InvalidInput(f"points[{j}].effort[0] = {float(volts[j])!r}: must be finite")
    outside = np.abs(volts) > max_voltage_v
    if outside.any():
        j = int(np.flatnonzero(outside)[0])
        if out_of_bounds == "refuse":
            raise InvalidInput(f"points[{j}].effort[0] = {float(volts[j])!r} V: outside "
                               f"+-{max_voltage_v} V")
    actions = np.clip(volts / max_voltage_v, -1.0, 1.0)
    return CheckedPlan(offset_ticks=int(ticks[0]), actions=actions,
                       clamped=int(outside.sum()))


class StampTicks:
    """Recent state stamps -> the tick counter of this node, for plans stamped with a state.

    Lookup is exact, or the nearest stamp within half a period (a stamp that went through a
    float conversion); anything older than the history or unknown returns None.
    """

    def __init__(self, period_s: float, history: int = 512) -> None:
        self.period_ns = int(round(period_s * NS_PER_S))
        self.tolerance_ns = int(0.5 * period_s * NS_PER_S)
        self._stamps: deque[tuple[int, int]] = deque(maxlen=history)   # (stamp, tick)
        self._ticks: dict[int, int] = {}
        self.skipped = 0               # ticks that no joint state came for (stamp gaps)

    def advance(self, stamp_ns: int) -> int:
        """The tick of the next joint state, recorded: the last tick plus the periods its stamp
        is past the last stamp (rounded, at least 1). Ticks the bridge never published (a
        serial outage) are so skipped, and the actions planned for them count as past; a
        stamp that repeats or steps back (a clock offset change) still advances one tick."""
        if not self._stamps:
            tick = 0
        else:
            last_ns, last_tick = self._stamps[-1]
            steps = max(1, round((stamp_ns - last_ns) / self.period_ns))
            self.skipped += steps - 1
            tick = last_tick + steps
        self.record(stamp_ns, tick)
        return tick

    @property
    def newest(self) -> tuple[int, int] | None:
        """(stamp_ns, tick) of the newest state recorded, or None before the first."""
        return self._stamps[-1] if self._stamps else None

    def record(self, stamp_ns: int, tick: int) -> None:
        """A repeated stamp maps to its newest tick, and keeps it when the older copy ages
        out of the history."""
        if len(self._stamps) == self._stamps.maxlen:
            oldest_ns, oldest_tick = self._stamps.popleft()
            if self._ticks.get(oldest_ns) == oldest_tick:
                del self._ticks[oldest_ns]
        self._stamps.append((stamp_ns, tick))
        self._ticks[stamp_ns] = tick

    def tick_of(self, stamp_ns: int) -> int | None:
        tick = self._ticks.get(stamp_ns)
        if tick is not None or not self._stamps:
            return tick
        if stamp_ns < self._stamps[0][0] - self.tolerance_ns:
            return None
        best_ns = min((s for s, _ in self._stamps), key=lambda s: abs(s - stamp_ns))
        return self._ticks[best_ns] if abs(best_ns - stamp_ns) <= self.tolerance_ns else None


class EpisodeStarts:
    """The tick each episode starts at, from the /rthcp/episode records, for a node that
    counts its ticks with ``StampTicks`` (the executor, the planner).

    A start record names the stamp of the episode's first state. It may come before that
    state (the bridge publishes it first) or after it (the state's callback ran first):
    ``on_event`` returns the start tick at once when that state was already counted, else
    ``on_tick`` says so at the state. Duplicates and records not newer than the newest one
    applied (latched re-deliveries to a node that starts late) change nothing.
    """

    def __init__(self, stamps: StampTicks) -> None:
        self.stamps = stamps
        self.in_episode = True                       # until a record says otherwise
        self.start_tick: int | None = None           # tick the newest episode started at
        self._pending_ns: int | None = None          # a start whose state has not come yet
        self._newest: tuple[int, int] | None = None  # (stamp_ns, 0 start | 1 end) applied

    def on_event(self, event: Any) -> tuple[bool, int | None]:
        """(applied, start tick) for an ``rthcp_core.bag.EpisodeEvent``; the start tick only
        when a start takes effect now, at a state already counted (a late record)."""
        key = (int(event.stamp_ns), 0 if event.event == "start" else 1)
        if self._newest is not None and key <= self._newest:
            return False, None
        self._newest = key
        self._pending_ns = None
        self.in_episode = event.event == "start"
        if not self.in_episode:
            return True, None
        newest = self.stamps.newest
        if newest is None or event.stamp_ns > newest[0] + self.stamps.tolerance_ns:
            self._pending_ns = int(event.stamp_ns)
            return True, None
        tick = self.stamps.tick_of(event.stamp_ns)
        if tick is None:       # began before this node's history: nothing of it to undo
            return True, None
        self.start_tick = tick
        return True, tick

    def on_tick(self, stamp_ns: int, tick: int) -> bool:
        """Whether the state just counted at ``tick`` is the first of a recorded episode."""
        if self._pending_ns is None or stamp_ns < self._pending_ns - self.stamps.tolerance_ns:
            return False
        self._pending_ns = None
        self.start_tick = tick
        return True


class ExecutorLogic:
    """The executor node without ROS: states tick an ActionBuffer, plans fill it.

    ``on_state`` is called once per accepted joint state and returns the voltage to send
    now; ``on_plan`` files a checked plan under the tick of the state it was planned from.
    Ticks follow the stamps (``StampTicks.advance``): after an outage the ticks no state
    came for are skipped, and their actions count as past. An episode start
    (``on_episode``) drops the previous episode's queued actions and refuses its late plans;
    its first d ticks (d: the newest plan's offset) play the fallback, as in the headless
    runner, and are not gaps. Gaps (fallback ticks) count once a planned action has played
    and while in an episode, so start-up and homing are not gaps.
    """

    def __init__(self, period_s: float, max_voltage_v: float, fallback_voltage_v: float = 0.0,
                 out_of_bounds: str = "clamp") -> None:
        if not abs(fallback_voltage_v) <= max_voltage_v:
            raise InvalidInput(f"fallback_voltage_v = {fallback_voltage_v!r}: must lie within "
                               f"+-{max_voltage_v} V")
        self.period_s = period_s
        self.max_voltage_v = max_voltage_v
        self.out_of_bounds = out_of_bounds
        self.buffer = ActionBuffer(fallback_action=fallback_voltage_v / max_voltage_v)
        self.stamps = StampTicks(period_s)
        self.episodes = EpisodeStarts(self.stamps)
        self.tick = -1                 # last tick popped
        self.states = 0                # joint states played (= commands sent)
        self.armed = False             # a planned action has played
        self.delay_steps = 0           # d: offset of the newest accepted plan's first point
        self._hold_until = 0           # ticks before this start an episode: fallback, no gap
        self.stale_plans = 0           # decided before the running episode's start
        self.early_plans = 0           # came before their state: held for it
        self._early: deque = deque(maxlen=8)   # (stamp_ns, checked plan) held
        self.gaps = 0
        self.max_consecutive_gaps = 0
        self._consecutive = 0
        self.refused_plans = 0
        self.unmatched_plans = 0       # stamp of no recent state
        self.clamped_efforts = 0

    def on_state(self, stamp_ns: int) -> tuple[float, bool]:
        """(voltage for this tick, whether a plan supplied it); never waits."""
        tick = self.stamps.advance(stamp_ns)
        if self.episodes.on_tick(stamp_ns, tick):
            self._begin_episode(tick)
        action, from_plan = self.buffer.pop(tick)
        self.tick = tick
        self.states += 1
        if self._early:
            self._file_early(stamp_ns, tick)
        if from_plan:
            self._consecutive = 0
            self.armed = True
        elif self.armed and self.in_episode and tick >= self._hold_until:
            self.gaps += 1
            self._consecutive += 1
            self.max_consecutive_gaps = max(self.max_consecutive_gaps, self._consecutive)
        return action * self.max_voltage_v, from_plan

    def on_plan(self, stamp_ns: int, times_from_start_s: Sequence[float],
                efforts: Sequence[Sequence[float]]):
        """Check and buffer a plan; returns the buffer's SubmitResult, None when the plan
        came before the state it was planned from (held for it, ``early_plans``), or raises
        InvalidInput (counted in ``refused_plans`` / ``unmatched_plans``) when it cannot be
        used."""
        try:
            plan = check_plan(times_from_start_s, efforts, self.period_s, self.max_voltage_v,
                              self.out_of_bounds)
        except InvalidInput:
            self.refused_plans += 1
            raise
        decided = self.stamps.tick_of(stamp_ns)
        if decided is None:
            newest = self.stamps.newest
            if newest is None or stamp_ns > newest[0] + self.stamps.tolerance_ns:
                # planned from a state this node has not seen yet (another topic, another
                # path through DDS): filed when that state comes (``on_state``)
                if len(self._early) == self._early.maxlen:
                    self.unmatched_plans += 1          # the oldest held one goes
                self._early.append((stamp_ns, plan))
                self.early_plans += 1
                return None
            self.unmatched_plans += 1
            raise InvalidInput(f"plan stamped {stamp_ns} ns matches no recent joint state")
        return self._file(decided, plan)

    def _file(self, decided: int, plan) -> SubmitResult:
        start = self.episodes.start_tick
        if start is not None and decided < start:   # planned in the previous episode
            self.stale_plans += 1
            return SubmitResult(accepted=False, late=False, superseded=False,
                                dropped_past=0, clamped=0, stored=0)
        self.clamped_efforts += plan.clamped
        result = self.buffer.submit(decided, decided + plan.offset_ticks, plan.actions,
                                    current_tick=self.tick + 1)
        if result.accepted:
            self.delay_steps = plan.offset_ticks
        return result

    def _file_early(self, stamp_ns: int, tick: int) -> None:
        """File the held plans planned from this state; drop those whose state never came."""
        tolerance = self.stamps.tolerance_ns
        waiting = deque(maxlen=self._early.maxlen)
        for plan_ns, plan in self._early:
            if abs(plan_ns - stamp_ns) <= tolerance:
                self._file(tick, plan)
            elif plan_ns < stamp_ns:                # its state was skipped (an outage)
                self.unmatched_plans += 1
            else:
                waiting.append((plan_ns, plan))
        self._early = waiting

    def on_episode(self, event: Any) -> bool:
        """An ``rthcp_core.bag.EpisodeEvent``; False when it was a duplicate or older."""
        applied, start_tick = self.episodes.on_event(event)
        if start_tick is not None:      # a late record: the planner decides at the next tick
            self._begin_episode(self.tick + 1)
        return applied

    def _begin_episode(self, first_decision: int) -> None:
        """The previous episode's queued actions go (a start record that comes after the
        new episode's first plan, which DDS does not rule out, drops that plan too: the
        next one covers); the d ticks from the episode's first decision on play the
        fallback, no gaps, as in the runner, where no plan can reach them either."""
        self.buffer.reset(clear_stats=False)
        self._hold_until = first_decision + self.delay_steps
        self._consecutive = 0

    @property
    def in_episode(self) -> bool:
        return self.episodes.in_episode

    @property
    def consecutive_gaps(self) -> int:
        return self._consecutive

    def counters(self) -> dict[str, int]:
        stats = self.buffer.stats
        return {"ticks": self.states, "skipped_ticks": self.stamps.skipped,
                "depth": self.buffer.depth(self.tick + 1),
                "gaps": self.gaps, "max_consecutive_gaps": self.max_consecutive_gaps,
                "fallback_ticks": stats.gaps, "played": stats.played_actions,
                "plans_accepted": stats.accepted_plans, "plans_late": stats.late_plans,
                "plans_superseded": stats.superseded_plans,
                "plans_ignored": stats.ignored_plans, "plans_refused": self.refused_plans,
                "plans_unmatched": self.unmatched_plans, "plans_stale": self.stale_plans,
                "plans_early": self.early_plans,
                "efforts_clamped": self.clamped_efforts,
                # arrived for a past tick, or queued for a tick no state came for (skipped)
                "actions_dropped_past": stats.dropped_past_actions + stats.expired_actions}


class DecisionSchedule:
    """When the planner decides: every d ticks, one inference at a time.

    ``on_state`` says whether the state of this tick starts a decision; a decision due while
    the previous inference still runs is taken on the first tick after it finished (late).
    Ticks skipped by an outage delay a decision without making it late.
    """

    def __init__(self, delay_steps: int) -> None:
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, int) or delay_steps < 1:
            raise InvalidInput(f"delay_steps = {delay_steps!r}: must be an integer >= 1")
        self.delay_steps = delay_steps
        self.tick = -1
        self.next_decision = 0
        self.busy = False
        self.decisions = 0
        self.late = 0                  # decisions taken after their scheduled tick
        self._due_while_busy = False

    def on_state(self, active: bool = True, tick: int | None = None) -> bool:
        """``tick``: the state's tick (``StampTicks.advance``); None counts one more."""
        self.tick = self.tick + 1 if tick is None else tick
        if not active:
            # nothing is due while inactive (between episodes): the first decision after it
            # is on time, not late
            self.next_decision = max(self.next_decision, self.tick + 1)
            self._due_while_busy = False
            return False
        if self.tick < self.next_decision:
            return False
        if self.busy:
            self._due_while_busy = True
            return False
        self.late += self._due_while_busy
        self._due_while_busy = False
        self.busy = True
        self.decisions += 1
        self.next_decision = self.tick + self.delay_steps
        return True

    def restart(self, tick: int) -> None:
        """A new episode: its first decision is due at ``tick``, not on the old d-grid."""
        self.next_decision = tick

    def done(self) -> None:
        """The inference in flight finished (published or failed)."""
        self.busy = False


@dataclass(frozen=True)
class DecisionJob:
    """A decision to take: from the state at ``tick``, within episode ``generation``."""

    tick: int
    generation: int


class PlannerLogic:
    """The planner node's bookkeeping without ROS or torch: which states start a decision,
    the mirror of what the executor plays, and episode starts.

    Ticks follow the stamps (``StampTicks.advance``) as in ``ExecutorLogic``, so both skip
    the same ticks. The mirror ``ActionBuffer`` holds the plans published, with the
    executor's fallback, so ``pending(k)`` is what the executor plays at k ... k+d-1. At an
    episode start the mirror is cleared (the executor drops the previous episode's actions
    and plays the fallback for d ticks) and a decision is due at the start state, as in the
    headless runner. A decision from the previous episode's states is stale: ``pending``
    returns None for it and ``record_plan`` refuses it, so it is never published.
    ``on_state`` / ``on_episode`` run in the ROS callback, ``pending`` / ``record_plan`` in
    the worker; one lock keeps an episode start and a plan's recording apart.
    """

    def __init__(self, delay_steps: int, period_s: float, fallback_action: float = 0.0) -> None:
        self.delay_steps = delay_steps
        self.stamps = StampTicks(period_s)
        self.episodes = EpisodeStarts(self.stamps)
        self.schedule = DecisionSchedule(delay_steps)
        self.mirror = ActionBuffer(fallback_action=fallback_action)
        self.generation = 0            # episode starts applied; each decision belongs to one
        self.stale_decisions = 0       # taken before an episode start: not published
        self._lock = threading.Lock()

    @property
    def in_episode(self) -> bool:
        return self.episodes.in_episode

    @property
    def tick(self) -> int:
        newest = self.stamps.newest
        return -1 if newest is None else newest[1]

    def on_state(self, stamp_ns: int) -> DecisionJob | None:
        """Count the state's tick; the decision to take from it, if one starts now (the
        caller holds it until the worker calls ``schedule.done()``)."""
        with self._lock:
            tick = self.stamps.advance(stamp_ns)
            if self.episodes.on_tick(stamp_ns, tick):
                self._begin_episode(tick)
            decide = self.schedule.on_state(self.episodes.in_episode, tick)
            self.mirror.pop(tick)
            return DecisionJob(tick, self.generation) if decide else None

    def on_episode(self, event: Any) -> bool:
        """An ``rthcp_core.bag.EpisodeEvent``; False when it was a duplicate or older."""
        with self._lock:
            applied, start_tick = self.episodes.on_event(event)
            if start_tick is not None:        # its start state is past: decide at the next
                self._begin_episode(self.tick + 1)
            return applied

    def _begin_episode(self, decide_at: int) -> None:
        self.mirror.reset(clear_stats=False)
        self.schedule.restart(decide_at)
        self.generation += 1

    def pending(self, job: DecisionJob) -> list[float] | None:
        """The d actions the executor plays at job.tick ...; None for a stale decision."""
        with self._lock:
            if job.generation != self.generation:
                self.stale_decisions += 1
                return None
            return self.mirror.pending(job.tick, self.delay_steps)

    def record_plan(self, job: DecisionJob, actions: Sequence[float]) -> bool:
        """Mirror a plan before it is published; False (do not publish) when an episode
        started while it was computed."""
        with self._lock:
            if job.generation != self.generation:
                self.stale_decisions += 1
                return False
            self.mirror.submit(job.tick, job.tick + self.delay_steps, actions,
                               current_tick=self.tick + 1)
            return True


# --------------------------------------------------------------------------- statistics

class Rolling:
    """The last ``window`` values of a measurement and their percentiles (for /diagnostics)."""

    def __init__(self, window: int = 20000) -> None:
        self._values: deque[float] = deque(maxlen=window)

    def add(self, value: float) -> None:
        self._values.append(float(value))

    def percentile(self, q: float) -> float:
        return float(np.percentile(self._values, q)) if self._values else math.nan

    def max(self) -> float:
        return max(self._values) if self._values else math.nan


class TickJitter:
    """Tick period deviation |t_k - t_{k-1} - dt| of a periodic loop, in seconds."""

    def __init__(self, period_s: float, window: int = 15000) -> None:
        self.period_s = period_s
        self.deviation_s = Rolling(window)
        self.overruns = 0            # periods longer than 2 dt (a tick was effectively missed)
        self._last: float | None = None

    def tick(self, now_s: float) -> None:
        if self._last is not None:
            period = now_s - self._last
            self.deviation_s.add(abs(period - self.period_s))
            self.overruns += period > 2.0 * self.period_s
        self._last = now_s


def format_value(value: Any) -> str:
    """A /diagnostics KeyValue string: ints plain, floats with 4 significant digits."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.4g}"
    return str(value)


def diagnostic_values(values: Mapping[str, Any]) -> list[tuple[str, str]]:
    return [(str(k), format_value(v)) for k, v in values.items()]


# --------------------------------------------------------------------------- transitions

@dataclass(frozen=True)
class Transition:
    state: np.ndarray
    action: float                # normalised: applied voltage / max_voltage_v
    reward: float
    next_state: np.ndarray
    terminated: bool
    episode_id: int


@dataclass
class EpisodeData:
    """One finished episode's transitions, as the learner feeds them to ``Learner.observe``."""

    episode: int                 # the bridge's episode number
    evaluation: bool
    terminated: bool
    transitions: list
    episode_return: float
    missing_ticks: int           # ticks expected from the records but not in the bag
    truncated: bool = False      # cut short: its end record says so (bridge stopped, reset)
    #                              or never came (recorder crash, bridge killed)

    @property
    def complete(self) -> bool:
        """Whether ``episode_return`` is the whole episode's: it has its end record and every
        tick in between. Others (a recorder started or stopped mid-episode) are learned from,
        but their partial return is no point of a learning curve."""
        return not self.truncated and self.missing_ticks == 0


class TransitionBuilder:
    """Joint states + episode records (any arrival order) -> transitions of whole episodes.

    An episode is the start record (episode number, stamp) and the end record of the same
    number between that stamp and the next start's. It is emitted once its end record is
    known and either every tick from its start to its end stamp is present or a later state
    shows no more will come. One whose end never comes (a bridge stopped without it, then
    restarted, numbering from 0 again) is closed, truncated, by the next start record once a
    state at or after that start shows it is over, so no episode ever spans two bridge runs.
    Transitions join consecutive ticks only (stamps one period apart, within a quarter
    period; a longer gap breaks the chain), take the action from the next state's effort
    (the voltage really applied in between), and are never made across an episode boundary;
    states outside every episode (homing) are dropped. States off the dt grid (a second
    publisher, a shifted republication: not a whole number of periods after the state
    before) are refused and counted (``off_grid_samples``): they made 5 and 15 ms
    "transitions". A state more than ``JUMP_NS`` ahead of the newest (a clock glitch) waits
    for a second state near it before it counts: alone, it moved the newest time for good
    and the states of the next episode were forgotten as old (``lone_samples`` counts those
    refused). An episode without a single transition (a recorder started late gets the
    latched records of episodes whose states it never saw) is not emitted.
    """

    KEEP_UNCLAIMED_NS = NS_PER_S    # states outside every known episode, kept this long
    JUMP_NS = NS_PER_S              # a state this far ahead of the newest needs a neighbour
    GRID_TOLERANCE = 0.25           # on the grid: within (strictly) this share of a period

    def __init__(self, task: TaskConfig) -> None:
        self.task = task
        self.period_ns = int(round(task.period_s * NS_PER_S))
        self._lone: JointSample | None = None           # far ahead, not confirmed yet
        self.off_grid_samples = 0    # in an episode, off its dt grid: refused
        self.lone_samples = 0        # far ahead of every other state, never confirmed
        self._samples: dict[int, JointSample] = {}
        self._starts: dict[tuple[int, int], Any] = {}   # (episode, start stamp) -> record
        self._caps: dict[tuple[int, int], int] = {}     # ... -> stamp of the next start
        self._ends: dict[tuple[int, int], Any] = {}     # (episode, end stamp) -> record
        self._done: set[tuple[int, int]] = set()        # (episode, start stamp) emitted
        self._newest_ns = 0
        self._next_id = 0
        self.dropped_samples = 0
        self.empty_episodes = 0      # finished with no transition (no states recorded)

    def add_sample(self, sample: JointSample) -> None:
        stamp, lone = sample.stamp_ns, self._lone
        if lone is not None and stamp == lone.stamp_ns:
            return                              # a duplicate confirms nothing
        if lone is not None and abs(stamp - lone.stamp_ns) <= self.JUMP_NS:
            self._lone = None                   # a second state near it: time went on there
            self._samples[lone.stamp_ns] = lone
            self._newest_ns = max(self._newest_ns, lone.stamp_ns)
        elif not self._newest_ns or stamp > self._newest_ns + self.JUMP_NS:
            if lone is not None:                # the earlier one never got a neighbour
                self.lone_samples += 1
            self._lone = sample
            return
        self._samples[stamp] = sample
        self._newest_ns = max(self._newest_ns, stamp)

    @property
    def refused_samples(self) -> int:
        """States refused as off the grid or as a lone far-future stamp."""
        return self.off_grid_samples + self.lone_samples

    def _periods(self, gap_ns: int) -> int:
        """How many whole periods ``gap_ns`` is (0 if it is no whole number >= 1)."""
        n = round(gap_ns / self.period_ns)
        ok = n >= 1 and abs(gap_ns - n * self.period_ns) < self.GRID_TOLERANCE * self.period_ns
        return n if ok else 0

    def _on_grid(self, stamps: list[int]) -> list[int]:
        """The sorted ``stamps`` on the dt grid: each a whole number of periods after the one
        kept before it. A state off that grid is kept only when the next is one period
        after it (a restarted bridge schedule shifts the grid); the others are refused."""
        kept: list[int] = []
        for i, stamp in enumerate(stamps):
            if kept and not self._periods(stamp - kept[-1]):
                if i + 1 == len(stamps) or self._periods(stamps[i + 1] - stamp) != 1:
                    continue
            kept.append(stamp)
        return kept

    def add_event(self, event: Any) -> None:
        """An ``rthcp_core.bag.EpisodeEvent`` (duplicates, e.g. latched re-deliveries, ignored)."""
        key = (event.episode, event.stamp_ns)
        if event.event != "start":
            self._ends.setdefault(key, event)
            return
        if key in self._done or key in self._starts:
            return
        # the start bounds every episode begun before it, and is bounded by any begun after
        for other, start in self._starts.items():
            if start.stamp_ns < event.stamp_ns:
                self._caps[other] = min(self._caps.get(other, event.stamp_ns), event.stamp_ns)
            elif start.stamp_ns > event.stamp_ns:
                self._caps[key] = min(self._caps.get(key, start.stamp_ns), start.stamp_ns)
        self._starts[key] = event

    def open_episodes(self) -> list[tuple[int, int]]:
        """(episode, start stamp) of the episodes started and not emitted yet."""
        return sorted((k for k in self._starts if k not in self._done), key=lambda k: k[1])

    def _end_of(self, key: tuple[int, int]) -> Any:
        """The end record of the episode started at ``key``, or None while none is known."""
        start, cap = self._starts[key], self._caps.get(key)
        for (number, stamp), end in self._ends.items():
            if number == start.episode and start.stamp_ns <= stamp and (cap is None
                                                                         or stamp < cap):
                return end
        return None

    def pop_finished(self, final: bool = False) -> list[EpisodeData]:
        """Episodes complete now; ``final`` (no more data will come) also emits partial ones."""
        out: list[EpisodeData] = []
        for key in self.open_episodes():
            start, end = self._starts[key], self._end_of(key)
            if end is None:           # superseded by a later start: over once a state says so
                cap = self._caps.get(key)
                if cap is None or not (self._newest_ns >= cap or final):
                    continue
                stamps = sorted(s for s in self._samples if start.stamp_ns <= s < cap)
                self._emit(out, key, start, None, stamps, None)
                continue
            stamps = sorted(s for s in self._samples if start.stamp_ns <= s <= end.stamp_ns)
            expected = end.tick - start.tick + 1
            # off-grid extras must not make an episode look whole before its last ticks came
            if not (self._newest_ns > end.stamp_ns or final
                    or len(self._on_grid(stamps)) >= expected):
                continue
            del self._ends[(end.episode, end.stamp_ns)]
            self._emit(out, key, start, end, stamps, expected)
        self._forget_old()
        return out

    def close_open(self, until_ns: int) -> list[EpisodeData]:
        """Episodes started by ``until_ns`` whose end record never came and never will (the
        recorder died at ``until_ns``): emitted truncated (not terminated) with their states
        up to ``until_ns``, so they neither pin later states in memory nor are lost."""
        out: list[EpisodeData] = []
        for key in self.open_episodes():
            start = self._starts[key]
            if start.stamp_ns > until_ns or self._end_of(key) is not None:
                continue
            # never into the next episode, whose start record did come
            cap = min(self._caps.get(key, until_ns + 1), until_ns + 1)
            stamps = sorted(s for s in self._samples if start.stamp_ns <= s < cap)
            self._emit(out, key, start, None, stamps, None)
        self._forget_old()
        return out

    def _emit(self, out: list, key: tuple[int, int], start, end, stamps: list[int],
              expected: int | None) -> None:
        """``expected`` ticks (None: as many as on the grid, the records do not say)."""
        self._done.add(key)
        kept = self._on_grid(stamps)
        self.off_grid_samples += len(stamps) - len(kept)
        episode = self._episode(start, end, kept, len(kept) if expected is None else expected)
        if episode.transitions:
            out.append(episode)
        else:
            self.empty_episodes += 1

    def _episode(self, start, end, stamps: list[int], expected: int) -> EpisodeData:
        episode_id = self._next_id
        self._next_id += 1
        transitions = []
        for before, after in zip(stamps, stamps[1:]):
            s0, s1 = self._samples[before], self._samples[after]
            if self._periods(after - before) != 1 or s1.applied_voltage_v is None:
                continue
            action = float(np.clip(s1.applied_voltage_v / self.task.max_voltage_v, -1, 1))
            reward = float(task_fn.reward(s1.state, action))
            terminated = bool(end is not None and end.terminated and after == end.stamp_ns)
            transitions.append(Transition(s0.state, action, reward, s1.state, terminated,
                                          episode_id))
        return EpisodeData(episode=start.episode, evaluation=bool(start.evaluation),
                           terminated=bool(end is not None and end.terminated),
                           transitions=transitions,
                           episode_return=float(sum(t.reward for t in transitions)),
                           missing_ticks=max(0, expected - len(stamps)),
                           truncated=end is None or end.truncated)

    def _forget_old(self) -> None:
        """Drop samples and records no open episode can still claim (bounded memory)."""
        open_starts = [self._starts[k].stamp_ns for k in self.open_episodes()]
        # with no episode open, the newest states may still belong to one whose start record
        # comes in the next split (recorded just after its first state): keep the last second
        horizon = min(open_starts) if open_starts else self._newest_ns - self.KEEP_UNCLAIMED_NS
        old = [s for s in self._samples if s < horizon]
        for stamp in old:
            del self._samples[stamp]
        self.dropped_samples += len(old)
        for key in [k for k in self._starts if k in self._done]:
            del self._starts[key]
            self._caps.pop(key, None)
        for key in [k for k, end in self._ends.items() if end.stamp_ns < horizon]:
            del self._ends[key]   # ends before every open start: orphans (latched history)


# --------------------------------------------------------------------------- node parameters

def _check_realtime_priority(priority: int) -> None:
    """SCHED_FIFO priorities run from 1 to 99; 0 keeps the normal scheduler."""
    _require(0 <= priority <= 99, "realtime_priority", priority, "must lie in [0, 99]")


@dataclass
class BridgeParams:
    """The bridge node: the robot (or its twin) behind /furuta/joint_states and /furuta/command."""

    backend: str = "sim"                 # "sim": the twin on a wall-clock timer; "serial": robot
    run_config: str = ""                 # RunConfig YAML shared by the nodes ("" = defaults)
    auto_reset: bool = True              # start the next episode by itself when one ends
    max_episodes: int = 0                # idle after this many episodes; states go on (0 = never)
    eval_every: int = 5                  # every N-th episode is a noise-free evaluation (0 never)
    realtime_priority: int = 0           # SCHED_FIFO priority of the node's threads (0 = normal)
    wait_for_subscribers: int = 0        # hold the first tick until joint states have this many
    diagnostics_period_s: float = 1.0    # /diagnostics publication period

    def __post_init__(self) -> None:
        _require(self.wait_for_subscribers >= 0, "wait_for_subscribers",
                 self.wait_for_subscribers, "must be >= 0")
        _require(self.backend in ("sim", "serial"), "backend", self.backend,
                 "must be 'sim' or 'serial'")
        _require(self.max_episodes >= 0, "max_episodes", self.max_episodes, "must be >= 0")
        _require(self.eval_every >= 0, "eval_every", self.eval_every, "must be >= 0")
        _check_realtime_priority(self.realtime_priority)
        _positive(self, "diagnostics_period_s", prefix="")


@dataclass
class ExecutorParams:
    """The executor node: plays one buffered action per joint state."""

    run_config: str = ""                 # RunConfig YAML (task.period_s, task.max_voltage_v)
    out_of_bounds: str = "clamp"         # plan efforts beyond V_max: "clamp" (count) | "refuse"
    fallback_voltage_v: float = 0.0      # sent on a tick no plan covers (a gap); only 0 V
    realtime_priority: int = 0           # SCHED_FIFO priority of the node's threads (0 = normal)
    diagnostics_period_s: float = 1.0    # /diagnostics publication period

    def __post_init__(self) -> None:
        _check_realtime_priority(self.realtime_priority)
        _require(self.out_of_bounds in ("clamp", "refuse"), "out_of_bounds", self.out_of_bounds,
                 "must be 'clamp' or 'refuse'")
        # a gap (a dead planner) must leave the robot at rest, and the planner's mirror
        # predicts 0 V on uncovered ticks
        _require(self.fallback_voltage_v == 0.0, "fallback_voltage_v",
                 self.fallback_voltage_v, "must be 0.0: a tick no plan covers plays 0 V")
        _positive(self, "diagnostics_period_s", prefix="")


@dataclass
class PlannerParams:
    """The planner node: d-step MPC on every d-th joint state, one inference at a time."""

    run_config: str = ""                 # RunConfig YAML (algorithm, d, planner, model, td3)
    checkpoint: str = ""                 # start weights ("" = untrained until /rthcp/checkpoint)
    calibration_plans: int = 50          # plans timed at start-up when delay_steps is 0
    calibration_margin: float = 1.5      # d = H_e,min(margin * T_i p99): the live graph is busier
    explore_without_episode: bool = True  # before any episode record: training (noise on)
    realtime_priority: int = 0           # SCHED_FIFO priority of the node's threads (0 = normal)
    diagnostics_period_s: float = 1.0    # /diagnostics publication period

    def __post_init__(self) -> None:
        _check_realtime_priority(self.realtime_priority)
        _require(self.calibration_plans >= 5, "calibration_plans", self.calibration_plans,
                 "must be >= 5")
        _require(isinstance(self.calibration_margin, (int, float))
                 and 1.0 <= self.calibration_margin <= 10.0, "calibration_margin",
                 self.calibration_margin, "must lie in [1, 10]")
        _positive(self, "diagnostics_period_s", prefix="")


@dataclass
class RecorderParams:
    """The recorder node: raw messages into a rosbag2 mcap bag."""

    output: str = "runs/bags"            # parent directory; each run records output/<bag_name>
    bag_name: str = ""                   # "" = rthcp_<YYYYmmdd_HHMMSS>
    topics: list[str] = field(
        default_factory=lambda: list(MESSAGE_TYPES))  # topics recorded: the graph's at once,
    #                                                   others once they have a publisher
    max_bag_duration_s: float = 30.0     # close a split after this long (0 = never)
    split_on_episode: bool = True        # also split just before each episode start record
    chunk_duration_s: float = 1.0        # a crash loses at most about this much data
    diagnostics_period_s: float = 1.0    # /diagnostics publication period

    def __post_init__(self) -> None:
        _require(len(self.topics) > 0 and all(t.startswith("/") for t in self.topics),
                 "topics", self.topics, "must be a non-empty list of absolute topic names")
        _require(self.max_bag_duration_s >= 0, "max_bag_duration_s", self.max_bag_duration_s,
                 "must be >= 0")
        _positive(self, "chunk_duration_s", "diagnostics_period_s", prefix="")
        _require("/" not in self.bag_name, "bag_name", self.bag_name, "must be a plain name")


@dataclass
class LearnerParams:
    """The learner node: bags in, checkpoints out."""

    run_config: str = ""                 # RunConfig YAML (model, td3, schedule)
    bag_dir: str = "runs/bags"           # a bag directory, or a directory of bag directories
    checkpoint_dir: str = "runs/checkpoints"  # where checkpoints are written (atomically)
    poll_period_s: float = 1.0           # how often the bag directory is scanned
    stale_split_s: float = 10.0          # an unfinished split untouched this long counts (crash)
    announce_period_s: float = 10.0      # at most one new checkpoint per this long
    keep_checkpoints: int = 5            # older checkpoint files are deleted
    nice: int = 10                       # added niceness: the planner and bridge come first
    diagnostics_period_s: float = 1.0    # /diagnostics publication period

    def __post_init__(self) -> None:
        _positive(self, "poll_period_s", "stale_split_s", "announce_period_s",
                  "diagnostics_period_s", prefix="")
        _require(self.keep_checkpoints >= 1, "keep_checkpoints", self.keep_checkpoints,
                 "must be >= 1")
        _require(0 <= self.nice <= 19, "nice", self.nice, "must lie in [0, 19]")
        _require(bool(self.bag_dir), "bag_dir", self.bag_dir, "must name a directory")
        _require(bool(self.checkpoint_dir), "checkpoint_dir", self.checkpoint_dir,
                 "must name a directory")


def describe_fields(cls: type) -> dict[str, str]:
    """Field name -> its ``# comment`` in the class source (the parameter description).

    The comment may sit on any line of the field (a default written over several lines),
    and goes on over the comment-only lines right below whose text is aligned under it
    (``#`` at the field's indent, then spaces); the parts are joined with spaces. A field
    without a comment gets ``generated_description``, which the tests refuse for every
    node parameter.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    parts: dict[str, list[str]] = {}
    try:
        source = textwrap.dedent(inspect.getsource(cls))
        tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
    except (OSError, TypeError, tokenize.TokenError, IndentationError):
        tokens = []
    depth = 0
    line_start = True       # the next code token opens a statement
    current = None          # the field whose statement (or comment below it) is being read
    in_statement = False
    comment_col = None      # column of the field's first comment
    last_line = 0           # the line a continuation comment must directly follow
    for i, tok in enumerate(tokens):
        if tok.type in (tokenize.INDENT, tokenize.DEDENT, tokenize.NEWLINE):
            depth += {tokenize.INDENT: 1, tokenize.DEDENT: -1}.get(tok.type, 0)
            line_start = True
            if tok.type == tokenize.NEWLINE and current is not None:
                in_statement, last_line = False, tok.start[0]
            else:
                current = None
            continue
        if tok.type == tokenize.COMMENT:
            if current is None:
                continue
            body = tok.string[1:]
            if in_statement:
                parts[current].append(body.strip())
                comment_col = tok.start[1] if comment_col is None else comment_col
                continue
            text_col = tok.start[1] + 1 + len(body) - len(body.lstrip())
            if comment_col is not None and tok.start[0] == last_line + 1 \
                    and text_col >= comment_col:
                parts[current].append(body.strip())
                last_line = tok.start[0]
            else:
                current = None
            continue
        if tok.type in (tokenize.NL, tokenize.ENDMARKER):
            continue
        if line_start:
            line_start = False
            current, in_statement, comment_col = None, False, None
            if depth == 1 and tok.type == tokenize.NAME and tok.string in names \
                    and i + 1 < len(tokens) and tokens[i + 1].string == ":":
                current, in_statement = tok.string, True
                parts[current] = []
    hints = typing.get_type_hints(cls)
    descriptions = {name: " ".join(p for p in texts if p) for name, texts in parts.items()}
    return {f.name: descriptions.get(f.name) or generated_description(f.name, hints[f.name])
            for f in dataclasses.fields(cls)}


def type_name(hint: Any) -> str:
    """An annotation as written: ``float``, ``list[str]``."""
    return str(hint) if typing.get_origin(hint) else getattr(hint, "__name__", str(hint))


def generated_description(name: str, hint: Any) -> str:
    """The description of a field that has no comment: ``"<name> (<type>)"``."""
    return f"{name} ({type_name(hint)})"


@dataclass(frozen=True)
class NodeParameter:
    """One ROS parameter of a node: what it declares, and what ``--help`` lists."""

    name: str            # dotted: "diagnostics_period_s", "task.period_s", "safety.max_voltage_v"
    default: Any
    type_name: str       # the field's annotation: "float", "list[str]"
    description: str     # the field's comment (describe_fields)
    group: str           # "node": its Params; "run": a RunConfig field; "extra": extra_sections


def _field_parameters(config: Any, prefix: str, group: str,
                      only: str | None = None) -> list[NodeParameter]:
    """The ROS-expressible fields of a dataclass tree (``only``: of that one field);
    mappings (``twin.param_errors``) have no ROS type and are left to the run_config YAML."""
    descriptions = describe_fields(type(config))
    hints = typing.get_type_hints(type(config))
    rows: list[NodeParameter] = []
    for f in dataclasses.fields(config):
        if only is not None and f.name != only:
            continue
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            rows += _field_parameters(value, f"{prefix}{f.name}.", group)
        elif not isinstance(value, dict):
            rows.append(NodeParameter(prefix + f.name, value, type_name(hints[f.name]),
                                      descriptions[f.name], group))
    return rows


def parameter_table(params: Any = None, run: Any = None, run_sections: Sequence[str] = (),
                    extra_sections: Mapping[str, Any] | None = None) -> list[NodeParameter]:
    """Every parameter a node declares, in declaration order: the fields of ``params`` (its
    ``<Node>Params`` instance), the ``run_sections`` of RunConfig ``run`` (a scalar field
    like ``seed`` or a whole section like ``task``; ``run``'s values are the defaults) and
    each extra section (``{"safety": SafetyConfig}``: a dataclass, or an instance of one).
    ``rthcp_ros.common`` declares these and prints them for ``--help``: one list for both.
    """
    rows = [] if params is None else _field_parameters(params, "", "node")
    if run_sections:
        known = {f.name for f in dataclasses.fields(run)}
        for section in run_sections:
            if section not in known:
                raise ValueError(f"run section {section!r}: not a field of "
                                 f"{type(run).__name__} ({sorted(known)})")
            rows += _field_parameters(run, "", "run", only=section)
    for section, extra in (extra_sections or {}).items():
        rows += _field_parameters(extra() if isinstance(extra, type) else extra,
                                  section + ".", "extra")
    return rows


def unflatten(values: Mapping[str, Any]) -> dict[str, Any]:
    """Dotted parameter names -> the nested dict ``from_dict`` takes:
    {'task.period_s': x} -> {'task': {'period_s': x}}."""
    nested: dict[str, Any] = {}
    for name, value in values.items():
        parts = name.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return nested


def merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge (override wins), for a RunConfig file + parameter overrides."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def require_known(names: Iterable[str], known: Iterable[str]) -> None:
    """Refuse a parameter the node does not declare (a typo would otherwise be ignored)."""
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ConfigError(f"unknown parameter(s) {unknown}; this node declares "
                          f"{sorted(known)}")


# --------------------------------------------------------------------------- networks

def networks_from_payload(payload: Mapping[str, Any], expected: Any = None
                          ) -> tuple[Any, Any, dict]:
    """(model, agent, meta) rebuilt from a learner checkpoint payload, for the planner.

    The architecture comes from the payload's own config. With ``expected`` (the planner's
    RunConfig) a checkpoint trained under another configuration is refused, ConfigError
    naming each field and both values (schedule.WEIGHTS_DEPEND_ON: algorithm, period,
    voltage range, physics, model and network sizes: a TD3 baseline's unfitted model, or
    one trained for 0.01 s, is no model to plan with here). Non-finite weights (a diverged
    learner: every plan would be a random +-V_max sample) and malformed parts raise
    InvalidInput naming them.
    """
    from rthcp_core.checkpoint import require_finite_tensors
    from rthcp_core.config import RunConfig, from_dict
    from rthcp_core.model import make_model
    from rthcp_core.schedule import require_same_networks
    from rthcp_core.td3 import TD3Agent

    for key in ("config", "model", "agent", "meta"):
        if key not in payload:
            raise InvalidInput(f"checkpoint payload lacks {key!r} (has {sorted(payload)})")
        if not isinstance(payload[key], Mapping):
            raise InvalidInput(f"checkpoint payload[{key!r}] is a "
                               f"{type(payload[key]).__name__}: expected a mapping")
    config = from_dict(RunConfig, dict(payload["config"]), "checkpoint config")
    if expected is not None:
        require_same_networks(dict(payload["config"]), expected, "the checkpoint")
    require_finite_tensors("checkpoint model", payload["model"])
    require_finite_tensors("checkpoint agent", payload["agent"])
    model = make_model(config.model, config.physics, config.task)
    try:
        model.load_state_dict(payload["model"])
    except (RuntimeError, KeyError, TypeError, ValueError) as err:
        raise InvalidInput(f"checkpoint model weights do not fit: {err}") from None
    model.eval()
    agent = TD3Agent(config.td3, config.seed)
    try:
        agent.load_state_dict(payload["agent"])
    except InvalidInput:
        raise
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as err:
        raise InvalidInput(f"checkpoint agent state does not load: {type(err).__name__}: "
                           f"{str(err)[:300]}") from None
    return model, agent, dict(payload["meta"])
