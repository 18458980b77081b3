"""rthcp_core.graph.ticks: state stamps -> node ticks."""
from __future__ import annotations

from rthcp_core.graph.ticks import EpisodeStarts, StampTicks
from rthcp_core.messages import EpisodeEvent

DT = 0.02
DT_NS = 20_000_000
T0 = 1_700_000_000_000_000_000


def test_stamp_ticks_exact_near_and_unknown():
    ticks = StampTicks(DT, history=4)
    for k in range(6):
        ticks.record(T0 + k * DT_NS, k)
    assert ticks.tick_of(T0 + 5 * DT_NS) == 5
    assert ticks.tick_of(T0 + 4 * DT_NS + 3_000_000) == 4          # within half a period
    assert ticks.tick_of(T0 + 0 * DT_NS) is None                    # evicted
    assert ticks.tick_of(T0 + 9 * DT_NS) is None                    # never seen


def test_stamp_ticks_repeated_stamp_keeps_its_newest_tick_when_the_older_copy_ages_out():
    ticks = StampTicks(DT, history=3)
    ticks.record(T0, 0)
    ticks.record(T0 + DT_NS, 1)
    ticks.record(T0, 2)                       # the same stamp again, newer tick
    assert ticks.tick_of(T0) == 2
    ticks.record(T0 + 2 * DT_NS, 3)           # the first copy of T0 ages out, not the second
    assert ticks.tick_of(T0) == 2
    ticks.record(T0 + 3 * DT_NS, 4)
    ticks.record(T0 + 4 * DT_NS, 5)           # now the second copy has aged out too
    assert ticks.tick_of(T0) is None


def test_a_start_waiting_for_its_state_leaves_the_older_queued_states_outside_the_episode():
    """A stalled node handles the start record (episode topic first) before homing states
    still queued: those were counted in the episode (executor gaps, a planner decision from
    a homing state that then kept the worker busy at the real start)."""
    ticks = StampTicks(DT)
    starts = EpisodeStarts(ticks)
    for k in range(60):
        ticks.advance(T0 + k * DT_NS)
    starts.on_event(EpisodeEvent("end", 0, 19, T0 + 19 * DT_NS))
    assert starts.on_event(EpisodeEvent("start", 1, 62, T0 + 62 * DT_NS)) == (True, None)
    assert not starts.in_episode                       # its state has not been counted
    for k in (60, 61):                                 # queued homing states
        assert not starts.on_tick(T0 + k * DT_NS, ticks.advance(T0 + k * DT_NS))
        assert not starts.in_episode
    assert starts.on_tick(T0 + 62 * DT_NS, ticks.advance(T0 + 62 * DT_NS))
    assert starts.in_episode and starts.start_tick == 62
    # an end record before that state (the start state lost) leaves it outside too
    assert starts.on_event(EpisodeEvent("end", 1, 70, T0 + 70 * DT_NS)) == (True, None)
    starts.on_event(EpisodeEvent("start", 2, 80, T0 + 80 * DT_NS))
    assert not starts.in_episode
    assert starts.on_tick(T0 + 81 * DT_NS, ticks.advance(T0 + 81 * DT_NS))   # 80 was lost
    assert starts.in_episode and starts.start_tick == 81
