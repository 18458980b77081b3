"""The executor node's bookkeeping without ROS: joint states tick the ActionBuffer the
headless runner uses, checked plans fill it."""
from __future__ import annotations

from collections import deque
from typing import Any, Sequence

from rthcp_core.graph.action_buffer import ActionBuffer, SubmitResult
from rthcp_core.graph.ticks import EpisodeStarts, StampTicks
from rthcp_core.messages import check_plan
from rthcp_core.validation import InvalidInput


#: fallback played this long from the first joint state with no plan received: say so once
NO_PLAN_WARNING_S = 5.0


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
        self.plans_received = 0
        self._first_tick: int | None = None
        self._warned_no_plan = False

    def on_state(self, stamp_ns: int) -> tuple[float, bool]:
        """(voltage for this tick, whether a plan supplied it); never waits."""
        tick = self.stamps.advance(stamp_ns)
        if self.episodes.on_tick(stamp_ns, tick):
            self._begin_episode(tick)
        action, from_plan = self.buffer.pop(tick)
        self.tick = tick
        self.states += 1
        if self._first_tick is None:
            self._first_tick = tick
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

    def waiting_too_long(self) -> bool:
        """True once, the first time NO_PLAN_WARNING_S have passed since the first joint
        state and no plan came at all (a planner not running, compiling, or on another
        ROS domain): the node warns then instead of playing 0 V in silence."""
        if self._warned_no_plan or self.plans_received or self._first_tick is None:
            return False
        if (self.tick - self._first_tick) * self.period_s < NO_PLAN_WARNING_S:
            return False
        self._warned_no_plan = True
        return True

    def on_plan(self, stamp_ns: int, times_from_start_s: Sequence[float],
                efforts: Sequence[Sequence[float]]):
        """Check and buffer a plan; returns the buffer's SubmitResult, None when the plan
        came before the state it was planned from (held for it, ``early_plans``), or raises
        InvalidInput (counted in ``refused_plans`` / ``unmatched_plans``) when it cannot be
        used."""
        self.plans_received += 1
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
        """An ``rthcp_core.messages.EpisodeEvent``; False when it was a duplicate or older."""
        applied, start_tick = self.episodes.on_event(event)
        if start_tick is not None:      # a late record: its start state has played
            self._begin_episode(self.tick + 1, start_tick)
        return applied

    def _begin_episode(self, first_decision: int, start_tick: int | None = None) -> None:
        """The previous episode's queued actions go; the d ticks from the episode's first
        decision on play the fallback, no gaps, as in the runner, where no plan can reach
        them either. A start record that comes late (``start_tick``: the episode began at
        a tick already played) keeps the plans decided from that tick on: DDS may deliver
        the new episode's first plan before its record, and dropping it cost d - 1 gaps."""
        if start_tick is None:
            self.buffer.reset(clear_stats=False)
        else:
            self.buffer.drop_plans_before(start_tick)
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
