"""rthcp_core.graph.executor_logic: the executor's buffer bookkeeping, alone and ticked
beside the planner's mirror as the nodes drive them."""
from __future__ import annotations

import pytest

from rthcp_core.graph.executor_logic import NO_PLAN_WARNING_S, ExecutorLogic
from rthcp_core.graph.planner_logic import PlannerLogic
from rthcp_core.messages import EpisodeEvent, plan_points
from rthcp_core.validation import InvalidInput

DT = 0.02
DT_NS = 20_000_000
T0 = 1_700_000_000_000_000_000


def _plan(logic: ExecutorLogic, k: int, d: int, actions, vmax: float = 4.0):
    points = plan_points(actions, d, DT, vmax)
    return logic.on_plan(T0 + k * DT_NS, [t for t, _ in points], [[v] for _, v in points])


def test_executor_plays_plans_and_a_late_plan_is_covered_by_the_previous_tail():
    logic = ExecutorLogic(DT, 4.0)
    played = []
    for k in range(12):
        if k == 2:                                   # on time: decided at 0, for ticks 2..6
            assert _plan(logic, 0, 2, [0.1, 0.2, 0.3, 0.4, 0.5]).accepted
        if k == 6:                                   # late: decided at 2 for 4..8, arrives at 6
            result = _plan(logic, 2, 2, [0.6, 0.7, 0.8, 0.9, 1.0])
            assert result.late and result.dropped_past == 2
        played.append(logic.on_state(T0 + k * DT_NS))
    volts = [round(v, 6) for v, _ in played]
    # ticks 4, 5 were still covered by the first plan's tail when the second one was late
    assert volts[:9] == [0.0, 0.0, 0.4, 0.8, 1.2, 1.6, 3.2, 3.6, 4.0]
    assert logic.gaps == 3 and logic.counters()["plans_late"] == 1   # ticks 9..11


def test_executor_counts_gaps_only_after_a_plan_played_and_inside_episodes():
    logic = ExecutorLogic(DT, 4.0)
    for k in range(5):                               # start-up: no plan yet, not gaps
        assert logic.on_state(T0 + k * DT_NS) == (0.0, False)
    assert logic.gaps == 0 and logic.counters()["fallback_ticks"] == 5
    _plan(logic, 4, 1, [0.5, 0.5])
    assert logic.on_state(T0 + 5 * DT_NS) == (2.0, True)
    assert logic.on_state(T0 + 6 * DT_NS) == (2.0, True)
    for k in range(7, 10):                           # the planner died: 0 V and gaps
        assert logic.on_state(T0 + k * DT_NS) == (0.0, False)
    assert logic.gaps == 3 and logic.max_consecutive_gaps == 3
    assert logic.on_episode(EpisodeEvent("end", 0, 9, T0 + 9 * DT_NS))
    logic.on_state(T0 + 10 * DT_NS)                  # homing: fallback, not a gap
    assert logic.gaps == 3 and not logic.in_episode


def test_executor_refuses_bad_and_unmatched_plans_and_counts_them():
    logic = ExecutorLogic(DT, 4.0)
    logic.on_state(T0)
    with pytest.raises(InvalidInput, match="matches no recent joint state"):
        _plan(logic, -7, 1, [0.1])                  # older than every state it knows
    with pytest.raises(InvalidInput, match="not increasing"):
        logic.on_plan(T0, [0.04, 0.02], [[1.0], [1.0]])
    logic.on_plan(T0, [0.02, 0.04], [[5.0], [1.0]])
    c = logic.counters()
    assert (c["plans_unmatched"], c["plans_refused"], c["efforts_clamped"]) == (1, 1, 1)
    with pytest.raises(InvalidInput, match="fallback_voltage_v"):
        ExecutorLogic(DT, 4.0, fallback_voltage_v=5.0)


def test_a_plan_that_comes_before_its_state_is_held_for_it():
    # the plan and the joint state travel on different topics: with d = 1 and a fast
    # planner the plan can overtake the state it was planned from, and was refused
    logic = ExecutorLogic(DT, 4.0)
    for k in range(3):
        logic.on_state(T0 + k * DT_NS)
    assert _plan(logic, 3, 1, [0.25, 0.5]) is None          # state 3 not seen yet
    assert logic.on_state(T0 + 3 * DT_NS) == (0.0, False)   # tick 3: the plan starts at 4
    assert logic.on_state(T0 + 4 * DT_NS) == (1.0, True)
    assert logic.on_state(T0 + 5 * DT_NS) == (2.0, True)
    # one whose state never comes (skipped by an outage) is dropped as unmatched
    assert _plan(logic, 7, 1, [0.25]) is None
    logic.on_state(T0 + 9 * DT_NS)
    c = logic.counters()
    assert c["plans_early"] == 2 and c["plans_unmatched"] == 1 and c["plans_accepted"] == 1


class _Graph:
    """ExecutorLogic and PlannerLogic ticked by the same joint states, as the nodes drive
    them: every decision is published at once (on time), and its actions encode the tick
    it was decided at (volts = tick / 1000), so a played voltage names its plan."""

    def __init__(self, d: int = 3, horizon: int = 5) -> None:
        self.d, self.horizon = d, horizon
        self.executor = ExecutorLogic(DT, 4.0)
        self.planner = PlannerLogic(d, DT)
        self.decisions: list[tuple[int, list[float]]] = []   # (tick, pending volts)
        self.played: dict[int, tuple[float, bool]] = {}      # stamp index -> (V, from plan)

    def state(self, k: int, publish: bool = True, to: str = "both") -> None:
        stamp = T0 + k * DT_NS
        if to != "planner":
            self.played[k] = self.executor.on_state(stamp)
        if to != "executor":
            self._decide(self.planner.on_state(stamp), publish)

    def event(self, kind: str, episode: int, k: int, to: str = "both") -> None:
        """An episode record, to both nodes or (delivered late to the other) to one."""
        event = EpisodeEvent(kind, episode, k, T0 + k * DT_NS)
        if to != "planner":
            self.executor.on_episode(event)
        if to != "executor":
            self.planner.on_episode(event)
            self._decide(self.planner.decide_at_late_start())   # as the planner node does

    def _decide(self, job, publish: bool = True) -> None:
        if job is None:
            return
        pending = self.planner.pending(job)
        assert pending is not None
        self.decisions.append((job.tick, [4.0 * a for a in pending]))
        actions = [job.tick / 4000.0] * self.horizon
        assert self.planner.record_plan(job, actions)
        if publish:
            _plan(self.executor, job.tick, self.d, actions)
        self.planner.schedule.done()


def test_an_outage_skips_its_ticks_on_both_sides_and_drops_their_actions_as_past():
    # backend serial: no joint states for 0.5 s, then the stream resumes 26 ticks on; the
    # plans decided before it must not play after it (they did, 560-600 ms old)
    graph = _Graph(d=3)
    for k in list(range(11)) + list(range(36, 48)):
        graph.state(k)
    ex = graph.executor
    assert ex.tick == 47 and ex.counters()["ticks"] == 23
    assert ex.counters()["skipped_ticks"] == 25
    after = [graph.played[k] for k in range(36, 48)]
    # ticks 36..38: the decision at 36 reaches tick 39 only, nothing older plays
    assert after[:3] == [(0.0, False)] * 3
    assert all(round(v * 1000) >= 36 for v, from_plan in after if from_plan)
    # the plan decided at tick 9 covered 12..16; its actions (and plan 6's for 11) are past
    assert ex.counters()["actions_dropped_past"] == 6 and ex.gaps == 3
    # the planner skipped the same ticks: decided at the first state after the outage,
    # on time (the outage is not the planner's lateness), predicting the 0 V that played
    assert (36, [0.0, 0.0, 0.0]) in graph.decisions
    assert graph.planner.schedule.late == 0


def test_homing_between_episodes_gives_no_gaps_with_every_plan_on_time():
    # backend serial: ~3 s of homing between episodes; each episode's first d ticks play
    # 0 V (no plan can reach them) and are not gaps (they were, d per episode after the first)
    graph, k = _Graph(d=3), 0
    for episode in range(4):
        graph.event("start", episode, k)
        start = k
        for _ in range(100):
            graph.state(k)
            k += 1
        graph.event("end", episode, k - 1)
        for _ in range(150):
            graph.state(k)
            k += 1
        assert graph.played[start] == graph.played[start + 1] == graph.played[start + 2] \
            == (0.0, False)
        assert graph.played[start + 3] == (pytest.approx(start / 1000), True)
    assert graph.executor.gaps == 0 and graph.executor.counters()["plans_late"] == 0


def test_a_new_episode_never_plays_or_predicts_the_previous_episodes_plans():
    # backend sim: episode 1 starts at the tick after episode 0's end, with plans from
    # episode 0 still queued (they played into it), and the planner on its old d-grid
    n, d = 20, 3
    graph = _Graph(d=d)
    graph.event("start", 0, 0)
    for k in range(n + 1):
        graph.state(k)
    graph.event("end", 0, n)
    graph.event("start", 1, n + 1)
    for k in range(n + 1, n + 12):
        graph.state(k)
    # the start state is decided from, with 0 V pending, as the runner's tick 0
    assert (n + 1, [0.0] * d) in graph.decisions
    assert [graph.played[n + 1 + j] for j in range(d)] == [(0.0, False)] * d
    assert all(round(v * 1000) >= n + 1
               for k, (v, from_plan) in graph.played.items() if k > n and from_plan)
    assert graph.executor.gaps == 0
    # a plan of episode 0 that arrives now is refused, not played
    result = _plan(graph.executor, n - 1, d, [0.9] * 5)
    assert not result.accepted and graph.executor.counters()["plans_stale"] == 1


def test_a_start_record_after_its_state_still_drops_the_old_plans():
    # the record is published first, but the state's callback may run first: the start
    # then applies to the tick already counted; the planner decides from that state at once,
    # predicting the runner's 0 V (the executor played the old plan's action there before
    # the record told it), and the executor holds 0 V (no gap) until that plan plays
    graph = _Graph(d=2)
    for k in range(10):
        graph.state(k)
    graph.event("end", 0, 9)
    graph.state(10)                          # episode 1's first state, its record not yet in
    graph.event("start", 1, 10)
    for k in range(11, 16):
        graph.state(k)
    assert graph.played[10] == (pytest.approx(0.008), True)        # not known to be new yet
    assert (10, [0.0, 0.0]) in graph.decisions
    assert graph.played[11] == (0.0, False)                        # old plans dropped
    assert graph.played[12] == (pytest.approx(0.010), True)
    assert graph.executor.gaps == 0


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("late", ["executor", "planner"])
def test_a_start_record_late_at_one_node_costs_no_gap(d, late):
    # DDS orders no two topics: one node may get a start record after the start state
    # (and, the executor, after the plan decided from it too). The executor dropped that
    # plan (d - 1 gaps) and the planner decided a tick late (1 gap); now the plan from the
    # start state plays from d ticks on, and the decisions after it predict what played
    # (the start decision too where the executor knew in time; else it played the old
    # plan's action at the start tick, before the record told it)
    graph, n = _Graph(d=d), 10
    for k in range(n):
        graph.state(k)
    graph.event("end", 0, n - 1)
    on_time = "planner" if late == "executor" else "executor"
    graph.event("start", 1, n, to=on_time)
    graph.state(n, to="executor")
    graph.state(n, to="planner")             # decides if it knows of the start: plan sent
    graph.event("start", 1, n, to=late)
    for k in range(n + 1, n + 4 * d):
        graph.state(k)
    assert graph.executor.gaps == 0
    assert [graph.played[n + d + j] for j in range(d)] == [(pytest.approx(n / 1000), True)] * d
    first = n if late == "planner" else n + 1
    checked = [(tick, pending) for tick, pending in graph.decisions
               if first <= tick and tick + d <= n + 4 * d - 1]
    assert len(checked) >= 2
    for tick, pending in checked:                      # volts, as played
        assert pending == [pytest.approx(graph.played[tick + j][0]) for j in range(d)], tick


def test_duplicate_and_older_episode_records_change_nothing():
    # latched records are re-delivered to a node that (re)starts: the newest one counts
    logic = ExecutorLogic(DT, 4.0)
    records = [EpisodeEvent("start", 0, 0, T0), EpisodeEvent("end", 0, 5, T0 + 5 * DT_NS),
               EpisodeEvent("start", 1, 8, T0 + 8 * DT_NS)]
    assert [logic.on_episode(r) for r in records] == [True, True, True]
    for k in range(10):
        logic.on_state(T0 + k * DT_NS)
    _plan(logic, 9, 1, [0.5, 0.5])
    assert [logic.on_episode(r) for r in records] == [False, False, False]
    assert logic.in_episode and logic.on_state(T0 + 10 * DT_NS) == (2.0, True)


def test_homing_states_still_queued_behind_a_start_record_are_not_in_the_episode():
    # a stalled graph handles the start record (episode topic first) before the last homing
    # states: they counted as gaps, and the planner decided from one, so the start state's
    # decision was skipped (busy) and the ticks after the d held ticks played 0 V
    graph, d = _Graph(d=2), 2
    graph.event("start", 0, 0)
    for k in range(20):
        graph.state(k)
    graph.event("end", 0, 19)
    for k in range(20, 60):
        graph.state(k)
    graph.event("start", 1, 62)                  # states 60, 61 still queued
    for k in range(60, 70):
        graph.state(k)
    assert graph.executor.gaps == 0
    assert [tick for tick, _ in graph.decisions if tick >= 20] == [62, 64, 66, 68]
    assert [graph.played[62 + j] for j in range(d)] == [(0.0, False)] * d
    assert graph.played[62 + d] == (pytest.approx(0.062), True)


def test_it_says_once_when_no_plan_came_for_five_seconds_of_states():
    silent = ExecutorLogic(DT, 4.0)
    warned = []
    for k in range(400):                                   # 8 s of states, no plan
        silent.on_state(T0 + k * DT_NS)
        if silent.waiting_too_long():
            warned.append(k)
    assert warned == [int(NO_PLAN_WARNING_S / DT)]         # once, 5 s after the first state
    served = ExecutorLogic(DT, 4.0)
    served.on_state(T0)
    served.on_plan(T0, [0.02], [[1.0]])
    for k in range(1, 400):
        served.on_state(T0 + k * DT_NS)
        assert not served.waiting_too_long()
