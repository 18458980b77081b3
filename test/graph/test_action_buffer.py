"""ActionBuffer: ordering rules, underflow, pending == pop, validation, and a reference model."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from rthcp_core.graph.action_buffer import ActionBuffer
from rthcp_core.validation import InvalidInput

SETTINGS = settings(derandomize=True, max_examples=200, deadline=None)
in_bounds = st.floats(-1.0, 1.0, allow_nan=False)
any_finite = st.floats(-3.0, 3.0, allow_nan=False)
plans = st.lists(in_bounds, min_size=0, max_size=12)


# -- properties -------------------------------------------------------------------------

@SETTINGS
@given(old=plans, new=plans, old_start=st.integers(0, 10), new_start=st.integers(0, 20))
def test_newer_plan_wins_from_its_first_tick_and_older_actions_before_it_stay(
        old, new, old_start, new_start):
    buffer = ActionBuffer()
    buffer.submit(1, old_start, old, current_tick=0)
    result = buffer.submit(2, new_start, new, current_tick=0)
    expected = {}
    for k, a in enumerate(old):
        if old_start + k < new_start:
            expected[old_start + k] = a
    for k, a in enumerate(new):
        expected[new_start + k] = a
    horizon = 40
    assert buffer.pending(0, horizon) == [expected.get(t, 0.0) for t in range(horizon)]
    assert result.accepted and not result.late
    assert result.superseded == (old_start + len(old) > new_start and len(old) > 0)
    assert buffer.depth(0) == len(expected)


@SETTINGS
@given(actions=plans, start=st.integers(0, 10), now=st.integers(0, 25))
def test_actions_for_past_ticks_are_dropped_and_counted(actions, start, now):
    buffer = ActionBuffer()
    result = buffer.submit(1, start, actions, current_tick=now)
    past = min(max(0, now - start), len(actions))
    assert result.dropped_past == past == buffer.stats.dropped_past_actions
    assert result.late == (start < now) and buffer.stats.late_plans == int(start < now)
    assert result.stored == len(actions) - past == buffer.depth(0)
    kept = actions[past:]
    first = max(start, now)
    assert buffer.pending(first, len(kept) + 2) == kept + [0.0, 0.0]
    assert buffer.depth(0) == buffer.depth(first)  # nothing stored before "now"


@SETTINGS
@given(first=plans.filter(bool), late=plans.filter(bool), first_id=st.integers(0, 100),
       id_back=st.integers(0, 100), late_start=st.integers(0, 10))
def test_out_of_order_plan_is_ignored_and_changes_nothing(first, late, first_id, id_back,
                                                          late_start):
    buffer = ActionBuffer()
    buffer.submit(first_id, 0, first, current_tick=0)
    before = buffer.pending(0, 30)
    result = buffer.submit(first_id - id_back, late_start, late, current_tick=0)
    assert not result.accepted and result.ignored and result.stored == 0
    assert buffer.pending(0, 30) == before
    assert buffer.stats.ignored_plans == 1 and buffer.stats.accepted_plans == 1
    assert buffer.newest_plan_id == first_id


@SETTINGS
@given(actions=plans, start=st.integers(0, 15), n_ticks=st.integers(1, 30),
       fallback=st.floats(-1.0, 1.0, allow_nan=False))
def test_underflow_plays_fallback_and_counts_one_gap_per_missing_tick(actions, start, n_ticks,
                                                                     fallback):
    buffer = ActionBuffer(fallback_action=fallback)
    buffer.submit(1, start, actions, current_tick=0)
    covered = set(range(start, start + len(actions)))
    played = [buffer.pop(t) for t in range(n_ticks)]
    for t, (action, from_plan) in enumerate(played):
        if t in covered:
            assert (action, from_plan) == (actions[t - start], True)
        else:
            assert (action, from_plan) == (fallback, False)
    missing = sum(1 for t in range(n_ticks) if t not in covered)
    assert buffer.stats.gaps == missing
    assert buffer.stats.played_actions == n_ticks - missing


@SETTINGS
@given(submits=st.lists(st.tuples(st.integers(0, 12), plans, st.integers(0, 6)), max_size=5),
       query_start=st.integers(0, 8), count=st.integers(0, 20))
def test_pending_equals_what_pop_returns(submits, query_start, count):
    buffer = ActionBuffer(fallback_action=0.25)
    for plan_id, (start, actions, now) in enumerate(submits):
        buffer.submit(plan_id, start, actions, current_tick=now)
    predicted = buffer.pending(query_start, count)
    played = [buffer.pop(query_start + i)[0] for i in range(count)]
    assert predicted == played
    # and afterwards, for the popped ticks, pending reports what was played
    if count:
        assert buffer.pending(query_start, count) == played


@SETTINGS
@given(actions=st.lists(in_bounds, min_size=1, max_size=10), data=st.data(),
       bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_plan_is_refused_naming_the_index_and_never_stored(actions, data, bad):
    buffer = ActionBuffer()
    buffer.submit(3, 0, [0.5, -0.5], current_tick=0)
    before_pending, before_stats = buffer.pending(0, 20), buffer.stats
    index = data.draw(st.integers(0, len(actions) - 1))
    poisoned = list(actions)
    poisoned[index] = bad
    with pytest.raises(InvalidInput, match=rf"at \[{index}\]"):
        buffer.submit(4, 1, poisoned, current_tick=0)
    assert buffer.pending(0, 20) == before_pending
    assert buffer.stats == before_stats
    assert buffer.submit(4, 1, actions, current_tick=0).accepted  # id 4 was not consumed


@SETTINGS
@given(actions=st.lists(any_finite, max_size=12), low=st.floats(-1.0, -0.1),
       high=st.floats(0.1, 1.0), now=st.integers(0, 4))
def test_out_of_bounds_actions_are_clamped_and_counted(actions, low, high, now):
    buffer = ActionBuffer(min_action=low, max_action=high)
    result = buffer.submit(1, 0, actions, current_tick=now)
    kept = actions[now:]
    assert buffer.pending(now, len(kept)) == [min(max(a, low), high) for a in kept]
    outside = sum(1 for a in kept if a < low or a > high)
    assert result.clamped == outside == buffer.stats.clamped_actions


# -- reference model --------------------------------------------------------------------

class _Reference:
    """The rules written as plainly as possible: one dict, full scans."""

    def __init__(self, fallback: float, history_len: int):
        self.fallback, self.history_len = fallback, history_len
        self.queued: dict[int, float] = {}
        self.plan_of: dict[int, int] = {}  # queued tick -> the plan it came from
        self.played: dict[int, float] = {}
        self.popped: list[int] = []
        self.newest: int | None = None
        self.next_tick: int | None = None
        self.gaps = self.ignored = self.dropped = self.clamped = self.superseded = 0

    def submit(self, plan_id, start, actions, now):
        """Return (accepted, late, superseded)."""
        if self.newest is not None and plan_id <= self.newest:
            self.ignored += 1
            return False, False, False
        self.newest = plan_id
        if self.next_tick is not None:
            now = max(now, self.next_tick)
        superseded = any(t >= start and t >= now for t in self.queued)
        self.superseded += superseded
        self.queued = {t: a for t, a in self.queued.items() if t < start}
        for k, a in enumerate(actions):
            if start + k < now:
                self.dropped += 1
                continue
            self.clamped += not -1.0 <= a <= 1.0
            self.queued[start + k] = min(max(a, -1.0), 1.0)
            self.plan_of[start + k] = plan_id
        return True, start < now, superseded

    def drop_plans_before(self, plan_id):
        old = [t for t in self.queued if self.plan_of[t] < plan_id]
        self.queued = {t: a for t, a in self.queued.items() if self.plan_of[t] >= plan_id}
        return len(old)

    def pop(self, tick):
        self.next_tick = tick + 1
        self.queued = {t: a for t, a in self.queued.items() if t >= tick}
        if tick in self.queued:
            action, from_plan = self.queued.pop(tick), True
        else:
            action, from_plan = self.fallback, False
            self.gaps += 1
        self.played[tick] = action
        self.popped.append(tick)
        return action, from_plan

    def pending(self, from_tick, count):
        out = []
        for t in range(from_tick, from_tick + count):
            source = self.played if self.next_tick is not None and t < self.next_tick \
                else self.queued
            out.append(source.get(t, self.fallback))
        return out

    def oldest_history_tick(self):
        return self.popped[-self.history_len:][0]


class BufferMachine(RuleBasedStateMachine):
    """Random interleavings of submit / pop / pending / depth against the reference."""

    @initialize(fallback=st.sampled_from([0.0, -0.3]), history_len=st.integers(1, 6))
    def start(self, fallback, history_len):
        self.buffer = ActionBuffer(fallback_action=fallback, history_len=history_len)
        self.ref = _Reference(fallback, history_len)
        self.tick = 0  # the executor's clock: next tick to pop
        self.plan_id = 0

    @rule(id_step=st.integers(-2, 3), start_offset=st.integers(-3, 6),
          actions=st.lists(any_finite, max_size=8), lag=st.integers(-2, 2))
    def submit(self, id_step, start_offset, actions, lag):
        self.plan_id += id_step
        start, now = self.tick + start_offset, self.tick + lag
        result = self.buffer.submit(self.plan_id, start, actions, current_tick=now)
        assert (result.accepted, result.late, result.superseded) == \
            self.ref.submit(self.plan_id, start, actions, now)

    @rule(advance=st.integers(0, 3))
    def pop(self, advance):
        self.tick += advance  # advance > 0 skips ticks, as an overrunning executor would
        assert self.buffer.pop(self.tick) == self.ref.pop(self.tick)
        self.tick += 1

    @rule(offset=st.integers(0, 8), count=st.integers(0, 10))
    def pending_ahead(self, offset, count):
        assert self.buffer.pending(self.tick + offset, count) == \
            self.ref.pending(self.tick + offset, count)

    @precondition(lambda self: self.ref.popped)
    @rule(back=st.integers(1, 8), count=st.integers(0, 10))
    def pending_behind(self, back, count):
        from_tick = self.tick - back
        if from_tick < self.ref.oldest_history_tick():
            with pytest.raises(InvalidInput, match="older than the played history"):
                self.buffer.pending(from_tick, count)
        else:
            assert self.buffer.pending(from_tick, count) == self.ref.pending(from_tick, count)

    @rule(back=st.integers(-1, 4))
    def drop_plans_before(self, back):
        plan_id = self.plan_id - back
        assert self.buffer.drop_plans_before(plan_id) == self.ref.drop_plans_before(plan_id)

    @rule(offset=st.integers(-3, 8))
    def depth(self, offset):
        tick = self.tick + offset
        assert self.buffer.depth(tick) == sum(1 for t in self.ref.queued if t >= tick)

    @invariant()
    def counters_agree(self):
        stats, ref = self.buffer.stats, self.ref
        assert (stats.gaps, stats.ignored_plans, stats.dropped_past_actions,
                stats.clamped_actions, stats.superseded_plans) == \
            (ref.gaps, ref.ignored, ref.dropped, ref.clamped, ref.superseded)


BufferMachine.TestCase.settings = settings(derandomize=True, max_examples=200, deadline=None,
                                           stateful_step_count=30)
TestBufferMatchesReference = BufferMachine.TestCase


# -- plain cases ------------------------------------------------------------------------

def test_late_plan_after_pops_never_stores_popped_ticks():
    buffer = ActionBuffer()
    buffer.submit(0, 0, [0.1, 0.2, 0.3], current_tick=0)
    assert buffer.pop(0) == (0.1, True)
    assert buffer.pop(1) == (0.2, True)
    # planner believes it is still tick 0; ticks 0 and 1 are already played
    result = buffer.submit(1, 0, [0.5, 0.6, 0.7, 0.8], current_tick=0)
    assert result.late and result.dropped_past == 2 and result.stored == 2
    assert result.superseded  # tick 2 (0.3) was pending
    assert buffer.pending(0, 4) == [0.1, 0.2, 0.7, 0.8]  # history, then the new plan
    assert buffer.pop(2) == (0.7, True)


def test_replacing_only_past_actions_is_not_a_supersede():
    buffer = ActionBuffer()
    buffer.submit(0, 0, [0.1, 0.2, 0.3], current_tick=0)
    result = buffer.submit(1, 0, [0.5] * 8, current_tick=5)  # ticks 0..2 are past now
    assert result.accepted and result.late and not result.superseded
    assert buffer.stats.superseded_plans == 0 and buffer.depth(0) == 3


def test_popping_a_tick_twice_or_backwards_is_refused():
    buffer = ActionBuffer()
    buffer.pop(5)
    with pytest.raises(InvalidInput, match="tick 5 was already popped"):
        buffer.pop(5)
    with pytest.raises(InvalidInput, match="tick 3"):
        buffer.pop(3)
    assert buffer.stats.gaps == 1


def test_skipped_ticks_expire_their_actions():
    buffer = ActionBuffer()
    buffer.submit(0, 0, [0.1, 0.2, 0.3, 0.4], current_tick=0)
    assert buffer.pop(2) == (0.3, True)
    stats = buffer.stats
    assert stats.expired_actions == 2 and stats.gaps == 0 and buffer.depth(0) == 1


def test_reset_starts_a_new_episode():
    buffer = ActionBuffer()
    buffer.submit(7, 0, [0.5, 0.6, 0.7], current_tick=0)
    buffer.pop(0)
    buffer.reset()
    assert buffer.newest_plan_id is None and buffer.next_tick is None
    assert buffer.stats.accepted_plans == 0
    assert buffer.depth(0) == 0  # the old episode's queued actions are gone
    assert buffer.pending(0, 3) == [0.0, 0.0, 0.0]
    assert buffer.submit(0, 0, [0.4], current_tick=0).accepted  # old ids forgotten
    assert buffer.pop(0) == (0.4, True)  # ticks restart
    assert buffer.pop(1) == (0.0, False)  # not the old plan's 0.6


def test_drop_plans_before_keeps_newer_plans_plan_order_and_tick_position():
    # a new episode whose start record came after its first plan: that plan stays
    buffer = ActionBuffer()
    buffer.submit(4, 6, [0.4] * 5, current_tick=5)       # previous episode: ticks 6..10
    buffer.pop(5)
    buffer.submit(6, 9, [0.6] * 5, current_tick=7)       # the new episode's: ticks 9..13
    assert buffer.drop_plans_before(6) == 3               # ticks 6, 7, 8 of plan 4
    assert buffer.pending(6, 4) == [0.0, 0.0, 0.0, 0.6]
    assert buffer.newest_plan_id == 6 and buffer.next_tick == 6
    assert not buffer.submit(5, 9, [0.5], current_tick=7).accepted   # order kept
    assert buffer.pop(6) == (0.0, False) and buffer.pop(9) == (0.6, True)
    assert buffer.drop_plans_before(7) == 4 and buffer.depth(0) == 0


def test_reset_can_keep_the_stats():
    buffer = ActionBuffer()
    buffer.submit(1, 0, [0.5], current_tick=0)
    buffer.pop(0)
    buffer.pop(1)
    buffer.reset(clear_stats=False)
    stats = buffer.stats
    assert (stats.accepted_plans, stats.played_actions, stats.gaps) == (1, 1, 1)
    assert buffer.newest_plan_id is None and buffer.depth(0) == 0


def test_stats_is_a_copy():
    buffer = ActionBuffer()
    buffer.stats.gaps += 5
    assert buffer.stats.gaps == 0


def test_played_history_is_bounded_by_history_len():
    """An executor pops for hours: what it remembers of played ticks must not grow."""
    buffer = ActionBuffer(history_len=4)
    for tick in range(50):
        buffer.submit(tick, tick, [0.01 * tick], current_tick=tick)
        buffer.pop(tick)
    assert len(buffer._played) == 4 and list(buffer._played_ticks) == [46, 47, 48, 49]
    assert buffer.pending(46, 4) == pytest.approx([0.46, 0.47, 0.48, 0.49])
    with pytest.raises(InvalidInput, match="from_tick 45"):
        buffer.pending(45, 1)


@pytest.mark.parametrize("kwargs, match", [
    ({"fallback_action": math.nan}, "fallback_action"),
    ({"fallback_action": 2.0}, "outside"),
    ({"min_action": 1.0, "max_action": -1.0}, "below"),
    ({"history_len": 0}, "history_len"),
])
def test_bad_construction_is_refused(kwargs, match):
    with pytest.raises(InvalidInput, match=match):
        ActionBuffer(**kwargs)


@pytest.mark.parametrize("call, match", [
    (lambda b: b.submit(1, 0, [[0.1, 0.2]], current_tick=0), "1-D"),
    (lambda b: b.submit(1, 0, ["x"], current_tick=0), "not numbers"),
    (lambda b: b.submit(True, 0, [0.1], current_tick=0), "plan_id"),
    (lambda b: b.submit(1, 0.5, [0.1], current_tick=0), "start_tick"),
    (lambda b: b.pending(0, -1), "count"),
    (lambda b: b.pop(1.0), "tick"),
])
def test_bad_arguments_are_refused(call, match):
    with pytest.raises(InvalidInput, match=match):
        call(ActionBuffer())


def test_accepts_numpy_inputs():
    buffer = ActionBuffer()
    result = buffer.submit(np.int64(1), np.int64(0), np.array([0.2, 0.3], dtype=np.float32),
                           current_tick=np.int64(0))
    assert result.stored == 2
    action, from_plan = buffer.pop(np.int64(0))
    assert isinstance(action, float) and from_plan and action == pytest.approx(0.2)
