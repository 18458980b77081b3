"""rthcp_core.ticks: state stamps -> node ticks."""
from __future__ import annotations

from rthcp_core.ticks import StampTicks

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
