"""Ticks from state stamps, for the nodes that count them (the executor, the planner).

A plan is stamped with the state it was planned from; ``StampTicks`` maps that stamp back
to the node's own tick (an outage skips ticks), and ``EpisodeStarts`` finds the tick each
episode starts at from the /rthcp/episode records.
"""
from __future__ import annotations

from collections import deque
from typing import Any

from rthcp_core.messages import NS_PER_S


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
    ``on_tick`` says so at the state. While a start waits for its state, ``in_episode``
    keeps its previous value: a stalled node handles the record (the episode topic is taken
    first) before older states still queued, and those (homing, or the previous episode's
    last) are not the new episode's. Duplicates and records not newer than the newest one
    applied (latched re-deliveries to a node that starts late) change nothing.
    """

    def __init__(self, stamps: StampTicks) -> None:
        self.stamps = stamps
        self.in_episode = True                       # until a record says otherwise
        self.start_tick: int | None = None           # tick the newest episode started at
        self._pending_ns: int | None = None          # a start whose state has not come yet
        self._newest: tuple[int, int] | None = None  # (stamp_ns, 0 start | 1 end) applied

    def on_event(self, event: Any) -> tuple[bool, int | None]:
        """(applied, start tick) for an ``rthcp_core.messages.EpisodeEvent``; the start tick only
        when a start takes effect now, at a state already counted (a late record)."""
        key = (int(event.stamp_ns), 0 if event.event == "start" else 1)
        if self._newest is not None and key <= self._newest:
            return False, None
        self._newest = key
        self._pending_ns = None
        if event.event != "start":
            self.in_episode = False
            return True, None
        newest = self.stamps.newest
        if newest is None or event.stamp_ns > newest[0] + self.stamps.tolerance_ns:
            self._pending_ns = int(event.stamp_ns)      # in_episode from its state on
            return True, None
        self.in_episode = True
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
        self.in_episode = True
        self.start_tick = tick
        return True
