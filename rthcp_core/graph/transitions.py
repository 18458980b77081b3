"""The learner's transitions: recorded joint states cut at the episode records, so no
transition is ever stitched across a reset, a second publisher or a lost tick."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rthcp_core.config import TaskConfig
from rthcp_core.messages import NS_PER_S, JointSample
from rthcp_core.system import task as task_fn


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
        """An ``rthcp_core.messages.EpisodeEvent``; duplicates (latched re-deliveries) are
        ignored."""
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
