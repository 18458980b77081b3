"""Time-indexed action buffer between a slow planner and a fixed-rate executor.

The planner needs longer than one control period, so each plan is a sequence of actions for
future ticks. The executor pops exactly one action per tick and must never wait: when no
plan covers a tick it plays a safe fallback (0 V) and counts a gap. The planner predicts the
state its new plan starts from by rolling the model through ``pending(...)``, so ``pending``
returns exactly what ``pop`` will play if no newer plan arrives, and, for the last
``history_len`` popped ticks, what ``pop`` did play (a planner that observes after the
executor popped the current tick still gets the true action for it).

Ordering rules (d-step MPC, paper Sec. IV-A):

* plans carry a ``plan_id`` that increases with the decision order; a plan whose id is not
  newer than the newest accepted one arrived out of order and is ignored;
* a newer plan supersedes older actions from its first tick on; older actions before that
  tick stay queued;
* ticks already past (``< current_tick``, or already popped) are never stored.

Threading: every public method takes one uncontended ``threading.Lock`` (tens of
nanoseconds), so pop and submit may run from different threads (an rclpy
MultiThreadedExecutor as well as the single-threaded one). No method blocks on anything
else; pop and submit allocate nothing beyond the plan stored.
"""
from __future__ import annotations

import math
import operator
import threading
from collections import deque
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from rthcp_core.validation import InvalidInput, require_finite


@dataclass(frozen=True)
class SubmitResult:
    """What one ``submit`` did, so the caller can log late or dropped plans per decision."""

    accepted: bool  # False: out-of-order plan, nothing changed
    late: bool  # start_tick was already in the past when the plan arrived
    superseded: bool  # it replaced at least one pending (not yet played) action
    dropped_past: int  # actions for ticks already past, not stored
    clamped: int  # stored actions that were outside [min_action, max_action]
    stored: int  # actions now queued from this plan

    @property
    def ignored(self) -> bool:
        return not self.accepted


@dataclass
class BufferStats:
    """Cumulative counters; ``ActionBuffer.stats`` hands out a copy."""

    accepted_plans: int = 0
    ignored_plans: int = 0  # out-of-order plans (plan_id <= newest accepted)
    late_plans: int = 0  # accepted plans whose start_tick was already past
    superseded_plans: int = 0  # accepted plans that replaced pending actions
    dropped_past_actions: int = 0  # submitted actions for past ticks, never stored
    clamped_actions: int = 0  # stored actions clamped into the bounds
    gaps: int = 0  # popped ticks with no planned action (fallback played)
    played_actions: int = 0  # popped ticks served from a plan
    expired_actions: int = 0  # queued actions discarded unplayed because pop skipped their tick


def _as_int(name: str, value) -> int:
    if isinstance(value, bool):
        raise InvalidInput(f"{name} must be an integer, got bool {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        raise InvalidInput(f"{name} must be an integer, got {type(value).__name__} {value!r}") \
            from None


class ActionBuffer:
    """Maps control ticks to normalised actions; see the module docstring for the rules."""

    def __init__(self, fallback_action: float = 0.0, min_action: float = -1.0,
                 max_action: float = 1.0, history_len: int = 64) -> None:
        for name, value in (("fallback_action", fallback_action), ("min_action", min_action),
                            ("max_action", max_action)):
            if not isinstance(value, (int, float, np.floating, np.integer)) \
                    or isinstance(value, bool) or not math.isfinite(value):
                raise InvalidInput(f"{name} must be a finite number, got {value!r}")
        if not min_action < max_action:
            raise InvalidInput(f"min_action {min_action} must be below max_action {max_action}")
        if not min_action <= fallback_action <= max_action:
            raise InvalidInput(f"fallback_action {fallback_action} is outside "
                               f"[{min_action}, {max_action}]")
        history_len = _as_int("history_len", history_len)
        if history_len < 1:
            raise InvalidInput(f"history_len must be >= 1, got {history_len}")
        self.fallback_action = float(fallback_action)
        self.min_action = float(min_action)
        self.max_action = float(max_action)
        self._lock = threading.Lock()
        self._ticks: deque[int] = deque()  # queued ticks, strictly ascending
        self._actions: dict[int, float] = {}  # tick -> action, same keys as _ticks
        self._plan_of: dict[int, int] = {}  # tick -> id of the plan it came from, same keys
        self._newest_plan_id: int | None = None
        self._next_tick: int | None = None  # first tick not yet popped
        self._played_ticks: deque[int] = deque(maxlen=history_len)  # last popped ticks
        self._played: dict[int, float] = {}  # popped tick -> action played
        self._stats = BufferStats()

    # -- planner side --------------------------------------------------------------------

    def submit(self, plan_id: int, start_tick: int, actions: Sequence[float],
               current_tick: int) -> SubmitResult:
        """Queue ``actions[k]`` for tick ``start_tick + k``.

        Non-finite actions raise InvalidInput before anything changes, even for a plan that
        would be ignored: a NaN means the planner is broken and must be seen.
        """
        plan_id = _as_int("plan_id", plan_id)
        start_tick = _as_int("start_tick", start_tick)
        current_tick = _as_int("current_tick", current_tick)
        try:
            values = np.asarray(actions, dtype=float)
        except (TypeError, ValueError) as error:
            raise InvalidInput(f"plan {plan_id} actions are not numbers: {error}") from None
        if values.ndim != 1:
            raise InvalidInput(f"plan {plan_id} actions must be a 1-D sequence, "
                               f"got shape {values.shape}")
        require_finite(f"plan {plan_id} actions", values)

        with self._lock:
            if self._newest_plan_id is not None and plan_id <= self._newest_plan_id:
                self._stats.ignored_plans += 1
                return SubmitResult(accepted=False, late=False, superseded=False,
                                    dropped_past=0, clamped=0, stored=0)
            self._newest_plan_id = plan_id
            # Ticks already popped are past too, whatever the caller believes "now" is.
            now = current_tick if self._next_tick is None else max(current_tick,
                                                                   self._next_tick)
            late = start_tick < now
            superseded = False
            while self._ticks and self._ticks[-1] >= start_tick:
                tick = self._ticks.pop()
                del self._actions[tick]
                del self._plan_of[tick]
                superseded = superseded or tick >= now
            first_kept = max(0, now - start_tick)
            dropped = min(first_kept, len(values))
            kept = values[first_kept:]
            clipped = np.clip(kept, self.min_action, self.max_action)
            clamped = int(np.count_nonzero(clipped != kept))
            for offset, action in enumerate(clipped.tolist()):
                tick = start_tick + first_kept + offset
                self._ticks.append(tick)
                self._actions[tick] = action
                self._plan_of[tick] = plan_id

            stats = self._stats
            stats.accepted_plans += 1
            stats.late_plans += late
            stats.superseded_plans += superseded
            stats.dropped_past_actions += dropped
            stats.clamped_actions += clamped
            return SubmitResult(accepted=True, late=late, superseded=superseded,
                                dropped_past=dropped, clamped=clamped, stored=len(clipped))

    def pending(self, from_tick: int, count: int) -> list[float]:
        """Actions for ticks from_tick .. from_tick+count-1; the planner's d-step prediction
        rolls these.

        Future ticks: what ``pop`` will play if no newer plan arrives (fallback where none is
        queued). Popped ticks within the history: what ``pop`` played; a tick that pop
        skipped was never played and reads as the fallback. Older ticks raise InvalidInput.
        """
        from_tick = _as_int("from_tick", from_tick)
        count = _as_int("count", count)
        if count < 0:
            raise InvalidInput(f"count must be >= 0, got {count}")
        with self._lock:
            fallback = self.fallback_action
            if self._next_tick is None or from_tick >= self._next_tick:
                get = self._actions.get
                return [get(tick, fallback) for tick in range(from_tick, from_tick + count)]
            oldest = self._played_ticks[0]
            if from_tick < oldest:
                raise InvalidInput(f"from_tick {from_tick} is older than the played history "
                                   f"(oldest kept tick is {oldest})")
            result = []
            for tick in range(from_tick, from_tick + count):
                source = self._played if tick < self._next_tick else self._actions
                result.append(source.get(tick, fallback))
            return result

    def depth(self, tick: int) -> int:
        """Number of queued actions at ticks >= ``tick``."""
        tick = _as_int("tick", tick)
        with self._lock:
            return sum(1 for queued in self._ticks if queued >= tick)

    # -- executor side -------------------------------------------------------------------

    def pop(self, tick: int) -> tuple[float, bool]:
        """Return (action, from_plan) for ``tick`` and discard everything older.

        Never waits: with nothing queued for the tick it returns the fallback and counts one
        gap. Ticks must increase; popping a tick twice is a caller bug and raises.
        """
        tick = _as_int("tick", tick)
        with self._lock:
            if self._next_tick is not None and tick < self._next_tick:
                raise InvalidInput(f"tick {tick} was already popped (next tick is "
                                   f"{self._next_tick}); ticks must increase")
            self._next_tick = tick + 1
            ticks, actions = self._ticks, self._actions
            while ticks and ticks[0] < tick:
                expired = ticks.popleft()
                del actions[expired], self._plan_of[expired]
                self._stats.expired_actions += 1
            if ticks and ticks[0] == tick:
                ticks.popleft()
                del self._plan_of[tick]
                action, from_plan = actions.pop(tick), True
                self._stats.played_actions += 1
            else:
                action, from_plan = self.fallback_action, False
                self._stats.gaps += 1
            history = self._played_ticks
            if len(history) == history.maxlen:
                del self._played[history[0]]
            history.append(tick)
            self._played[tick] = action
            return action, from_plan

    # -- bookkeeping ---------------------------------------------------------------------

    @property
    def stats(self) -> BufferStats:
        with self._lock:
            return replace(self._stats)

    @property
    def newest_plan_id(self) -> int | None:
        return self._newest_plan_id

    @property
    def next_tick(self) -> int | None:
        """First tick not yet popped (None before the first pop)."""
        return self._next_tick

    def drop_plans_before(self, plan_id: int) -> int:
        """Forget the queued actions of plans older than ``plan_id``; returns how many.

        For a new episode whose start became known only after some of its plans were
        queued: those stay, the previous episode's go. Plan order and tick position stay
        too, unlike ``reset``.
        """
        plan_id = _as_int("plan_id", plan_id)
        with self._lock:
            # a newer plan replaces every queued tick from its first on, so plan ids never
            # decrease along the queued ticks: the older plans' ticks are a prefix
            ticks, dropped = self._ticks, 0
            while ticks and self._plan_of[ticks[0]] < plan_id:
                tick = ticks.popleft()
                del self._actions[tick], self._plan_of[tick]
                dropped += 1
            return dropped

    def reset(self, clear_stats: bool = True) -> None:
        """Forget queued actions, plan order and tick position (new episode, ticks restart)."""
        with self._lock:
            self._ticks.clear()
            self._actions.clear()
            self._plan_of.clear()
            self._newest_plan_id = None
            self._next_tick = None
            self._played_ticks.clear()
            self._played.clear()
            if clear_stats:
                self._stats = BufferStats()
