"""rthcp_core.ros_logic: what the ROS nodes decide, tested without ROS."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from rthcp_core import task as task_fn
from rthcp_core.bag import EpisodeEvent
from rthcp_core.config import ConfigError, RunConfig, SafetyConfig, SerialConfig, TaskConfig, \
    from_dict
from rthcp_core.ros_logic import (BridgeParams, DecisionSchedule, ExecutorLogic,
                                  ExecutorParams, LearnerParams, PlannerLogic, PlannerParams,
                                  RecorderParams, StampTicks, TickJitter, TransitionBuilder,
                                  JointSample, check_plan, describe_fields, diagnostic_values,
                                  format_value, generated_description, joint_state_fields,
                                  joint_state_sample, merge, networks_from_payload, ns_to_stamp,
                                  parameter_table, plan_points, require_known, stamp_to_ns,
                                  unflatten)
from rthcp_core.validation import InvalidInput

DT = 0.02
DT_NS = 20_000_000
T0 = 1_700_000_000_000_000_000


# --------------------------------------------------------------------------- joint states

def test_joint_state_round_trip_and_any_name_order():
    names, pos, vel, eff = joint_state_fields([0.1, 3.0, -1.0, 2.0], 1.5)
    assert names == ["rotor", "pendulum"] and eff == [1.5, 0.0]
    s = joint_state_sample(T0, names, pos, vel, eff)
    np.testing.assert_array_equal(s.state, [0.1, 3.0, -1.0, 2.0])
    assert s.applied_voltage_v == 1.5 and s.stamp_ns == T0
    swapped = joint_state_sample(T0, ["pendulum", "rotor"], [3.0, 0.1], [2.0, -1.0], [0.0, 1.5])
    np.testing.assert_array_equal(swapped.state, s.state)
    assert swapped.applied_voltage_v == 1.5


def test_joint_state_without_effort_has_no_voltage():
    assert joint_state_sample(T0, ["rotor", "pendulum"], [0, 0], [0, 0], []).applied_voltage_v \
        is None


@pytest.mark.parametrize("names, pos, vel, eff, field", [
    (["rotor", "arm"], [0, 0], [0, 0], [0, 0], "JointState.name"),
    (["rotor"], [0], [0], [0], "JointState.name"),
    (["rotor", "rotor"], [0, 0], [0, 0], [0, 0], "JointState.name"),
    (["rotor", "pendulum"], [0, 0, 0], [0, 0], [0, 0], "JointState.position"),
    (["rotor", "pendulum"], [0, 0], [0], [0, 0], "JointState.velocity"),
    (["rotor", "pendulum"], [0, 0], [0, 0], [0], "JointState.effort"),
    (["rotor", "pendulum"], [0, math.nan], [0, 0], [0, 0], "JointState.position[1]"),
    (["rotor", "pendulum"], [0, 0], [math.inf, 0], [0, 0], "JointState.velocity[0]"),
    (["rotor", "pendulum"], [0, 0], [0, 0], [math.nan, 0], "JointState.effort[0]"),
])
def test_bad_joint_state_is_refused_naming_the_field(names, pos, vel, eff, field):
    with pytest.raises(InvalidInput, match=field.replace("[", r"\[").replace("]", r"\]")):
        joint_state_sample(T0, names, pos, vel, eff)


def test_joint_state_without_stamp_is_refused():
    with pytest.raises(InvalidInput, match="header.stamp"):
        joint_state_sample(0, ["rotor", "pendulum"], [0, 0], [0, 0], [0, 0])


def test_stamp_conversions_invert():
    sec, nanosec = ns_to_stamp(T0 + 123)
    assert stamp_to_ns(sec, nanosec) == T0 + 123 and 0 <= nanosec < 1_000_000_000


# --------------------------------------------------------------------------- plans

def test_plan_points_then_check_plan_round_trip():
    actions = [0.5, -1.0, 0.25, 0.0, 1.0]
    points = plan_points(actions, delay_steps=2, period_s=DT, max_voltage_v=4.0)
    assert [round(t / DT) for t, _ in points] == [2, 3, 4, 5, 6]
    plan = check_plan([t for t, _ in points], [[v] for _, v in points], DT, 4.0)
    assert plan.offset_ticks == 2 and plan.clamped == 0
    np.testing.assert_allclose(plan.actions, actions)


@pytest.mark.parametrize("times, efforts, match", [
    ([], [], "no points"),
    ([0.04, 0.04], [[1.0], [1.0]], r"points\[1\].time_from_start .* not increasing"),
    ([0.06, 0.04], [[1.0], [1.0]], r"points\[1\].time_from_start .* not increasing"),
    ([0.04, 0.08], [[1.0], [1.0]], r"points\[1\].time_from_start .* skips ticks"),
    ([0.05], [[1.0]], "tick grid"),
    ([-0.04], [[1.0]], ">= 0"),
    ([0.04], [[1.0, 2.0]], r"points\[0\].effort has 2 values"),
    ([0.04], [[]], r"points\[0\].effort has 0 values"),
    ([0.04, 0.06], [[1.0], [math.nan]], r"points\[1\].effort\[0\]"),
    ([0.04, 0.06], [[1.0]], "2 times but 1 efforts"),
])
def test_bad_plan_is_refused_naming_the_point(times, efforts, match):
    with pytest.raises(InvalidInput, match=match):
        check_plan(times, efforts, DT, 4.0)


def test_out_of_bounds_effort_is_clamped_and_counted_or_refused():
    plan = check_plan([0.04, 0.06, 0.08], [[9.0], [-4.5], [1.0]], DT, 4.0, "clamp")
    np.testing.assert_allclose(plan.actions, [1.0, -1.0, 0.25])
    assert plan.clamped == 2
    with pytest.raises(InvalidInput, match=r"points\[0\].effort\[0\] = 9.0 V: outside"):
        check_plan([0.04, 0.06], [[9.0], [1.0]], DT, 4.0, "refuse")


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


# --------------------------------------------------------------------------- executor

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


def test_decision_schedule_every_d_and_late_when_busy():
    sched = DecisionSchedule(3)
    decided = []
    for k in range(7):
        if sched.on_state():
            decided.append(k)
            sched.done()
    assert decided == [0, 3, 6] and sched.late == 0
    sched = DecisionSchedule(2)
    assert sched.on_state()                          # tick 0, inference runs long
    assert [sched.on_state() for _ in range(3)] == [False, False, False]   # ticks 1..3
    sched.done()
    assert sched.on_state() and sched.late == 1      # tick 4 (was due at 2)
    assert not sched.on_state(active=True)
    with pytest.raises(InvalidInput):
        DecisionSchedule(0)


def test_decision_schedule_does_not_call_the_first_decision_after_a_pause_late():
    # between episodes (homing on the robot) the planner is inactive: nothing is due then,
    # so the new episode's first decision is on time (it was counted late, and the planner's
    # /diagnostics said WARN "decisions late" after every homing)
    sched = DecisionSchedule(2)
    assert sched.on_state()                                      # tick 0
    sched.done()
    assert not sched.on_state()                                  # tick 1
    assert [sched.on_state(active=False) for _ in range(10)] == [False] * 10
    assert sched.on_state() and sched.late == 0                  # tick 12
    sched.done()
    assert not sched.on_state() and sched.on_state()             # ticks 13, 14: every d
    sched.done()
    assert sched.on_state(active=False) is False and sched.late == 0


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

    def state(self, k: int, publish: bool = True) -> None:
        stamp = T0 + k * DT_NS
        self.played[k] = self.executor.on_state(stamp)
        job = self.planner.on_state(stamp)
        if job is None:
            return
        pending = self.planner.pending(job)
        assert pending is not None
        self.decisions.append((job.tick, [4.0 * a for a in pending]))
        actions = [job.tick / 4000.0] * self.horizon
        assert self.planner.record_plan(job, actions)
        if publish:
            _plan(self.executor, k, self.d, actions)
        self.planner.schedule.done()

    def event(self, kind: str, episode: int, k: int) -> None:
        event = EpisodeEvent(kind, episode, k, T0 + k * DT_NS)
        self.executor.on_episode(event)
        self.planner.on_episode(event)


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


def test_decision_schedule_counts_an_outage_as_no_late_decision():
    sched = DecisionSchedule(2)
    assert sched.on_state(tick=0)
    sched.done()
    assert sched.on_state(tick=30) and sched.late == 0    # ticks 1..29 never came
    sched.done()
    assert not sched.on_state(tick=31) and sched.on_state(tick=32) and sched.late == 0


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
    # then applies to the tick already counted, and the planner decides at the next state;
    # the executor holds 0 V (no gap) until that decision's plan can play
    graph = _Graph(d=2)
    for k in range(10):
        graph.state(k)
    graph.event("end", 0, 9)
    graph.state(10)                          # episode 1's first state, its record not yet in
    graph.event("start", 1, 10)
    for k in range(11, 16):
        graph.state(k)
    assert (11, [0.0, 0.0]) in graph.decisions
    assert graph.played[11] == graph.played[12] == (0.0, False)   # old plans dropped
    assert graph.played[13] == (pytest.approx(0.011), True)
    assert graph.executor.gaps == 0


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


def test_a_decision_from_the_previous_episode_is_not_published_or_mirrored():
    planner = PlannerLogic(2, DT)
    assert planner.on_state(T0).tick == 0
    planner.schedule.done()
    assert planner.on_state(T0 + DT_NS) is None
    job = planner.on_state(T0 + 2 * DT_NS)   # in flight while the episode changes
    assert job.tick == 2 and planner.on_state(T0 + 3 * DT_NS) is None
    planner.on_episode(EpisodeEvent("end", 0, 3, T0 + 3 * DT_NS))
    planner.on_episode(EpisodeEvent("start", 1, 4, T0 + 4 * DT_NS))
    assert planner.on_state(T0 + 4 * DT_NS) is None          # busy: due, taken once done
    assert not planner.record_plan(job, [0.5] * 5) and planner.stale_decisions == 1
    assert planner.pending(job) is None
    planner.schedule.done()
    new = planner.on_state(T0 + 5 * DT_NS)
    assert new.tick == 5 and planner.pending(new) == [0.0, 0.0]
    assert planner.schedule.late == 1        # the start's decision waited for the old one


# --------------------------------------------------------------------------- transitions

def _sample(k: int, state, volts: float | None) -> JointSample:
    return JointSample(T0 + k * DT_NS, np.asarray(state, dtype=float), volts)


def test_transitions_never_cross_a_reset_and_take_the_applied_voltage():
    task = TaskConfig()
    builder = TransitionBuilder(task)
    rng = np.random.default_rng(0)
    states = rng.normal(size=(10, 4))
    # episode 0: ticks 0..3 (4 states), ends terminated; episode 1: ticks 4..9
    events = [EpisodeEvent("start", 0, 0, T0), EpisodeEvent("end", 0, 3, T0 + 3 * DT_NS, True),
              EpisodeEvent("start", 1, 4, T0 + 4 * DT_NS, evaluation=True),
              EpisodeEvent("end", 1, 9, T0 + 9 * DT_NS)]
    builder.add_event(events[1])                     # an end record before its states
    for k in range(10):
        builder.add_sample(_sample(k, states[k], 0.4 * k))
        if k == 5:
            builder.add_event(events[0])
    builder.add_event(events[3])
    builder.add_event(events[2])
    builder.add_event(events[2])                     # a latched duplicate
    episodes = builder.pop_finished()
    assert [e.episode for e in episodes] == [0, 1]
    first, second = episodes
    assert len(first.transitions) == 3 and len(second.transitions) == 5
    assert second.evaluation and not first.evaluation
    for t in first.transitions + second.transitions:   # no transition spans ticks 3 -> 4
        assert not (np.allclose(t.state, states[3]) and np.allclose(t.next_state, states[4]))
    t0 = first.transitions[0]
    assert t0.action == pytest.approx(0.4 * 1 / task.max_voltage_v)   # effort of state 1
    assert t0.reward == pytest.approx(float(task_fn.reward(states[1], t0.action)))
    assert [t.terminated for t in first.transitions] == [False, False, True]
    assert not any(t.terminated for t in second.transitions)
    assert first.transitions[0].episode_id != second.transitions[0].episode_id
    assert builder.pop_finished() == []              # emitted once


def test_transitions_wait_for_missing_states_and_break_at_a_stamp_gap():
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0))
    builder.add_event(EpisodeEvent("end", 0, 5, T0 + 5 * DT_NS))
    for k in (0, 1, 2, 4, 5):                        # tick 3 lost
        builder.add_sample(_sample(k, [0, 0, 0, 0], 1.0))
    assert builder.pop_finished() == []              # could still arrive
    builder.add_sample(_sample(7, [0, 0, 0, 0], 1.0))  # a later state: it will not
    (episode,) = builder.pop_finished()
    assert len(episode.transitions) == 3 and episode.missing_ticks == 1   # 0-1, 1-2, 4-5


def test_states_outside_episodes_are_dropped():
    builder = TransitionBuilder(TaskConfig())
    for k in range(3):                               # homing, before any episode
        builder.add_sample(_sample(k, [0, 0, 0, 0], 0.0))
    builder.add_event(EpisodeEvent("start", 0, 3, T0 + 3 * DT_NS))
    builder.add_sample(_sample(3, [0, 0, 0, 0], 0.0))
    builder.pop_finished()
    assert builder.dropped_samples == 3


def test_first_state_recorded_before_its_start_record_in_the_previous_split_is_kept():
    # the recorder cuts a split just before each start record; a first state taken from DDS
    # before that record lands in the previous split, and the learner pops episodes after
    # every split: that state was dropped as "outside every episode" (a lost transition and
    # missing_ticks 1 for such an episode)
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0))
    for k in range(5):
        builder.add_sample(_sample(k, [0, 0, 0, 0], 1.0))
    builder.add_event(EpisodeEvent("end", 0, 4, T0 + 4 * DT_NS))
    builder.add_sample(_sample(5, [0, 0, 0, 0], 1.0))          # episode 1's first state
    (first,) = builder.pop_finished()                           # end of split 0
    assert len(first.transitions) == 4
    builder.add_event(EpisodeEvent("start", 1, 5, T0 + 5 * DT_NS))
    for k in range(6, 10):
        builder.add_sample(_sample(k, [0, 0, 0, 0], 1.0))
    builder.add_event(EpisodeEvent("end", 1, 9, T0 + 9 * DT_NS))
    (second,) = builder.pop_finished()
    assert len(second.transitions) == 4 and second.missing_ticks == 0
    # states outside every episode still go once they are a second old (memory stays bounded)
    for k in range(10, 70):
        builder.add_sample(_sample(k, [0, 0, 0, 0], 0.0))
        builder.pop_finished()
    assert len(builder._samples) <= 51


def test_an_episode_a_recorder_crash_left_open_is_closed_truncated_and_frees_memory():
    # the crash-left split holds episode 0's and 1's starts and 6 states, no end record;
    # episode 2 began after the crash (another bag): left open. Nothing is emitted twice
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0, evaluation=True))
    for k in range(6):
        builder.add_sample(_sample(k, [0.1 * k, 0, 0, 0], 1.0))
    assert builder.pop_finished() == []                         # waits for an end record
    builder.add_event(EpisodeEvent("start", 1, 4, T0 + 4 * DT_NS))   # cap: ticks 0..3
    builder.add_event(EpisodeEvent("start", 2, 9, T0 + 9 * DT_NS))   # after the crash
    episode, later = builder.close_open(until_ns=T0 + 5 * DT_NS)
    assert episode.episode == 0 and episode.truncated and episode.evaluation
    assert not episode.terminated and len(episode.transitions) == 3
    assert not any(t.terminated for t in episode.transitions)  # cut, not a terminal state
    assert later.episode == 1 and len(later.transitions) == 1   # states 4, 5
    assert builder.close_open(until_ns=T0 + 5 * DT_NS) == []    # each emitted once
    builder.add_event(EpisodeEvent("start", 0, 0, T0))          # a latched re-delivery
    builder.add_event(EpisodeEvent("end", 0, 6, T0 + 6 * DT_NS))
    assert builder.pop_finished() == []                         # already emitted
    builder.add_event(EpisodeEvent("end", 2, 70, T0 + 70 * DT_NS))
    for k in range(9, 80):                                      # nothing open pins states
        builder.add_sample(_sample(k, [0, 0, 0, 0], 0.0))
        builder.pop_finished()
    assert len(builder._samples) <= 51


def _bridge_run(builder: TransitionBuilder, first_k: int, episodes: int, steps: int,
                leave_last_open: bool) -> list:
    """One bridge run as the learner reads it: episodes numbered from 0, ticks from 0, each
    split popped at once; the last episode may lack its end record (the bridge was killed)."""
    emitted = []
    for episode in range(episodes):
        first = first_k + episode * steps
        builder.add_event(EpisodeEvent("start", episode, episode * steps, T0 + first * DT_NS))
        for k in range(first, first + steps):
            builder.add_sample(_sample(k, [0, float(first_k + episode), 0, 0], 1.0))
        if not (leave_last_open and episode == episodes - 1):
            builder.add_event(EpisodeEvent("end", episode, (episode + 1) * steps - 1,
                                           T0 + (first + steps - 1) * DT_NS))
        emitted += builder.pop_finished()
    return emitted


def test_a_bridge_restart_without_an_end_record_never_joins_two_runs():
    # run 1 is killed in episode 2 (no end record); run 2 numbers episodes and ticks from 0
    # again. Keyed by episode number, run 2's episode 2 took run 1's start: one episode of
    # 198 transitions over both runs, and run 1's episode 2 kept all later states in memory
    builder = TransitionBuilder(TaskConfig())
    run1 = _bridge_run(builder, 0, episodes=3, steps=10, leave_last_open=True)
    assert [(e.episode, len(e.transitions)) for e in run1] == [(0, 9), (1, 9)]
    run2 = _bridge_run(builder, 1000, episodes=4, steps=10, leave_last_open=False)
    cut, *rest = run2
    assert (cut.episode, len(cut.transitions), cut.truncated, cut.terminated) == (2, 9, True,
                                                                                False)
    assert not cut.complete and all(e.complete for e in rest)
    assert [(e.episode, len(e.transitions)) for e in rest] == [(0, 9), (1, 9), (2, 9), (3, 9)]
    for episode in run2:                       # every transition inside one bridge episode
        assert all(t.state[1] == t.next_state[1] for t in episode.transitions)
    assert builder.open_episodes() == [] and len(builder._samples) <= 51


def test_an_episode_left_open_by_a_restart_is_closed_before_its_number_comes_again():
    # run 1 ends in episode 9 without an end record; run 2 never reaches episode 9: the open
    # episode pinned every later state in memory (450 states after run 2's 400)
    builder = TransitionBuilder(TaskConfig())
    _bridge_run(builder, 0, episodes=10, steps=50, leave_last_open=True)
    run2 = _bridge_run(builder, 10_000, episodes=8, steps=50, leave_last_open=False)
    assert run2[0].episode == 9 and run2[0].truncated and len(run2) == 9
    assert builder.open_episodes() == [] and len(builder._samples) <= 51


def test_latched_records_of_unrecorded_episodes_give_no_episode_and_no_logged_return():
    # a recorder started at tick 2800 gets the latched records of episodes 0..4 (no states)
    # and of episode 5 (running since tick 2500): those came out with 0 transitions and
    # return 0.0, episode 5 with a partial return, all as complete episodes
    builder = TransitionBuilder(TaskConfig())
    for episode in range(5):
        builder.add_event(EpisodeEvent("start", episode, episode * 500,
                                       T0 + episode * 500 * DT_NS, evaluation=episode == 4))
        builder.add_event(EpisodeEvent("end", episode, episode * 500 + 499,
                                       T0 + (episode * 500 + 499) * DT_NS,
                                       evaluation=episode == 4))
    builder.add_event(EpisodeEvent("start", 5, 2500, T0 + 2500 * DT_NS))
    for k in range(2800, 3200):
        builder.add_sample(_sample(k, [0, np.pi, 0, 0], 0.5))
        if k == 2999:
            builder.add_event(EpisodeEvent("end", 5, 2999, T0 + k * DT_NS))
        if k == 3000:
            builder.add_event(EpisodeEvent("start", 6, 3000, T0 + k * DT_NS))
    (partial,) = builder.pop_finished()
    assert builder.empty_episodes == 5
    assert partial.episode == 5 and len(partial.transitions) == 199
    assert partial.missing_ticks == 300 and not partial.truncated and not partial.complete
    builder.add_event(EpisodeEvent("end", 6, 3199, T0 + 3199 * DT_NS))
    (whole,) = builder.pop_finished()
    assert whole.episode == 6 and whole.complete and len(whole.transitions) == 199


def test_an_episode_whose_end_record_says_truncated_is_learned_from_but_not_complete():
    """The bridge stopped or /furuta/reset mid-episode: every tick recorded, yet its return
    is no whole episode's (it was logged as one)."""
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0))
    for k in range(40):
        builder.add_sample(_sample(k, [0, np.pi, 0, 0], 0.5))
    builder.add_event(EpisodeEvent("end", 0, 39, T0 + 39 * DT_NS, truncated=True))
    (cut,) = builder.pop_finished()
    assert len(cut.transitions) == 39 and cut.missing_ticks == 0
    assert cut.truncated and not cut.complete and not cut.terminated


# --------------------------------------------------------------------------- parameters

@pytest.mark.parametrize("cls, values, name", [
    (BridgeParams, {"backend": "usb"}, "backend = 'usb'"),
    (BridgeParams, {"eval_every": -1}, "eval_every = -1"),
    (BridgeParams, {"realtime_priority": 120}, "realtime_priority = 120"),
    (ExecutorParams, {"out_of_bounds": "wrap"}, "out_of_bounds = 'wrap'"),
    (ExecutorParams, {"diagnostics_period_s": 0}, "diagnostics_period_s = 0"),
    (PlannerParams, {"calibration_plans": 1}, "calibration_plans = 1"),
    (RecorderParams, {"topics": ["furuta/joint_states"]}, "topics = "),
    (RecorderParams, {"bag_name": "a/b"}, "bag_name = 'a/b'"),
    (LearnerParams, {"nice": 30}, "nice = 30"),
    (LearnerParams, {"keep_checkpoints": 0}, "keep_checkpoints = 0"),
    (ExecutorParams, {"fallback_voltage_v": "zero"}, "fallback_voltage_v = 'zero'"),
    # the planner's mirror predicts 0 V on uncovered ticks, and a gap must leave the robot
    # at rest: another fallback is refused, not silently mispredicted
    (ExecutorParams, {"fallback_voltage_v": 1.0}, "fallback_voltage_v = 1.0: must be 0.0"),
])
def test_invalid_node_parameters_name_the_parameter_and_value(cls, values, name):
    with pytest.raises(ConfigError, match=name.replace("[", r"\[")):
        from_dict(cls, values, cls.__name__)


NODE_PARAMS = (BridgeParams, ExecutorParams, PlannerParams, RecorderParams, LearnerParams)


def test_no_node_parameter_falls_back_to_the_generated_description():
    # every node's own parameters, every RunConfig field a node can expose (all sections,
    # flattened) and the bridge's safety and serial sections: --help showed 20 of them as
    # "actor_lr (float)"
    assert describe_fields(TaskConfig)["period_s"].startswith("control period")
    assert describe_fields(BridgeParams)["backend"].startswith('"sim"')
    rows = [row for cls in NODE_PARAMS for row in parameter_table(cls())]
    rows += parameter_table(run=RunConfig(), run_sections=[f.name for f in
                                                           dataclasses.fields(RunConfig)])
    rows += parameter_table(extra_sections={"safety": SafetyConfig, "serial": SerialConfig})
    assert len(rows) > 150
    # generated_description: "<field name> (<type>)"
    generated = [row.name for row in rows
                 if row.description.startswith(row.name.split(".")[-1] + " (")]
    assert generated == []


@dataclasses.dataclass
class _Commented:
    """A class with every comment layout describe_fields reads."""

    plain: int = 1                 # one line
    wrapped: float = 2.0           # a comment that goes on
    #                                over two more lines,
    #                                aligned under it
    spread: list[int] = dataclasses.field(
        default_factory=lambda: [1, 2])  # on the last line of the field
    bare: str = ""
    # a section comment, not aligned: no field's
    after: bool = True             # after the section comment

    def method(self) -> None:
        plain = 3                  # a local, not the field
        del plain


def test_describe_fields_joins_continued_comments_and_reads_multi_line_fields():
    described = describe_fields(_Commented)
    assert described == {
        "plain": "one line",
        "wrapped": "a comment that goes on over two more lines, aligned under it",
        "spread": "on the last line of the field",
        "bare": "bare (str)",                       # generated_description("bare", str)
        "after": "after the section comment"}
    assert generated_description("bare", str) == "bare (str)"
    assert generated_description("xs", list[int]) == "xs (list[int])"
    serial = describe_fields(SerialConfig)
    assert serial["clock_drift_ppm"].endswith("ceramic resonators (Arduino Mega, Uno) up to 5000")
    assert serial["spin_before_state_s"].endswith("0 = block in select throughout")
    assert describe_fields(RecorderParams)["topics"].startswith("topics recorded")


def test_parameter_table_lists_what_a_node_declares_in_order():
    run = from_dict(RunConfig, {"seed": 7, "task": {"period_s": 0.01}})
    rows = parameter_table(ExecutorParams(), run, ["seed", "task"], {"safety": SafetyConfig})
    names = [row.name for row in rows]
    node = [f.name for f in dataclasses.fields(ExecutorParams)]
    task = ["task." + f.name for f in dataclasses.fields(TaskConfig)]
    safety = ["safety." + f.name for f in dataclasses.fields(SafetyConfig)]
    assert names == node + ["seed"] + task + safety
    by_name = {row.name: row for row in rows}
    # defaults come from the given run config (a run_config file), types from the fields
    assert by_name["seed"].default == 7 and by_name["seed"].type_name == "int"
    assert by_name["task.period_s"].default == 0.01
    assert by_name["task.period_s"].description == describe_fields(TaskConfig)["period_s"]
    assert by_name["out_of_bounds"].group == "node" and by_name["seed"].group == "run"
    assert by_name["safety.max_voltage_v"].group == "extra"
    # mappings have no ROS type: twin.param_errors is left to the YAML file
    twin = parameter_table(run=RunConfig(), run_sections=["twin"])
    assert "twin.substeps" in {r.name for r in twin}
    assert "twin.param_errors" not in {r.name for r in twin}
    assert parameter_table(RecorderParams())[2].type_name == "list[str]"
    with pytest.raises(ValueError, match="run section 'tsak'"):
        parameter_table(run=RunConfig(), run_sections=["tsak"])


def test_descriptions_say_what_the_ros_nodes_do_with_the_parameter():
    # the learner declares the whole schedule section; five fields only the headless runner
    # reads, and max_episodes said "stop publishing" while the idle bridge publishes on
    from rthcp_core.config import ScheduleConfig
    schedule = describe_fields(ScheduleConfig)
    for name in ("stop_return", "eval_every", "eval_episodes", "final_eval_episodes",
                 "checkpoint_every"):
        assert "ROS: ignored" in schedule[name], (name, schedule[name])
    assert "ROS" not in schedule["learning_starts"]
    max_episodes = describe_fields(BridgeParams)["max_episodes"]
    assert "idle" in max_episodes and "stop publishing" not in max_episodes


def test_parameter_table_unflatten_merge_rebuild_the_run_config():
    run = RunConfig()
    flat = {row.name: row.default for row in
            parameter_table(run=run, run_sections=[f.name for f in dataclasses.fields(run)])}
    assert flat["task.max_voltage_v"] == 4.0 and "twin.param_errors" not in flat
    values = dict(flat)
    values["planner.horizon"] = 7
    rebuilt = from_dict(RunConfig, merge({"twin": {"param_errors": {}}}, unflatten(values)))
    assert rebuilt.planner.horizon == 7 and rebuilt.twin.param_errors == {}
    assert rebuilt.task == run.task
    require_known(["task.period_s"], flat)
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) \['task.perod_s'\]"):
        require_known(["task.perod_s"], flat)


def test_diagnostic_value_formatting():
    assert format_value(3) == "3" and format_value(True) == "true"
    assert format_value(0.000123456) == "0.0001235" and format_value(math.nan) == "nan"
    assert format_value(np.float32(2.5)) == "2.5" and format_value("x") == "x"
    assert diagnostic_values({"gaps": 0, "t": 1.5}) == [("gaps", "0"), ("t", "1.5")]


def test_tick_jitter_measures_period_deviation():
    jitter = TickJitter(DT)
    for t in (0.0, 0.020, 0.041, 0.060, 0.130):
        jitter.tick(t)
    assert jitter.deviation_s.max() == pytest.approx(0.05)
    assert jitter.overruns == 1


# --------------------------------------------------------------------------- networks

def test_networks_from_a_learner_payload_plan_like_the_learner():
    from rthcp_core.schedule import Learner
    config = from_dict(RunConfig, {"td3": {"hidden_sizes": [32, 32]}})
    learner = Learner(config, capacity=100)
    payload = learner.checkpoint_payload(step=7, episode=1)
    model, agent, meta = networks_from_payload(payload)
    assert meta["step"] == 7
    states = torch.randn(5, 4)
    torch.testing.assert_close(agent.policy(states), learner.agent.policy(states))
    actions = torch.zeros(5)
    with torch.no_grad():
        torch.testing.assert_close(model.step(states, actions), learner.model.step(states,
                                                                                  actions))
    with pytest.raises(InvalidInput, match="lacks 'agent'"):
        networks_from_payload({k: v for k, v in payload.items() if k != "agent"})


# --------------------------------------------------------------------------- review 7: input

def _small_payload(**config):
    from rthcp_core.schedule import Learner
    run = from_dict(RunConfig, {"td3": {"hidden_sizes": [16, 16]}, **config})
    return run, Learner(run, capacity=50).checkpoint_payload(step=7, episode=1)


@pytest.mark.parametrize("part", ["model", "actor", "optimizer"])
def test_networks_from_payload_refuses_non_finite_weights_naming_the_tensor(part):
    """A checksum-valid checkpoint of NaN weights was loaded and planned with: every score
    NaN, so every plan a random +-4 V sample. Refused; the planner keeps its weights."""
    _, payload = _small_payload()
    if part == "model":
        payload["model"]["net.0.weight"][1, 2] = float("nan")
        where = r"checkpoint model\['net.0.weight'\] has 1 non-finite"
    elif part == "actor":
        payload["agent"]["actor"]["net.2.bias"][:] = float("inf")
        where = r"checkpoint agent\['actor'\]\['net.2.bias'\] has 16 non-finite"
    else:
        payload["agent"]["critic_optimizer"]["param_groups"][0]["lr"] = 1e-3   # a float: fine
        payload["agent"]["critic1"]["net.0.weight"][0, 0] = float("nan")
        where = r"checkpoint agent\['critic1'\]\['net.0.weight'\]"
    with pytest.raises(InvalidInput, match=where):
        networks_from_payload(payload)


def test_networks_from_payload_refuses_a_checkpoint_of_another_run_configuration():
    """A TD3-baseline checkpoint (model never fitted), or one trained for 0.01 s and 8 V,
    was planned with silently: with the planner's config given, ConfigError names each
    field that differs and both values."""
    planner_run, own = _small_payload()
    networks_from_payload(own, expected=planner_run)
    _, foreign = _small_payload(algorithm="td3", delay_steps=1, model={"kind": "mlp"},
                                task={"period_s": 0.01, "max_voltage_v": 8.0})
    with pytest.raises(ConfigError, match=r"algorithm = 'td3' there, 'rthcp' here; model.kind "
                                          r"= 'mlp' there, 'hybrid' here; task.max_voltage_v = "
                                          r"8.0 there, 4.0 here; task.period_s = 0.01 there"):
        networks_from_payload(foreign, expected=planner_run)
    _, wider = _small_payload(td3={"hidden_sizes": [32, 32]})
    with pytest.raises(ConfigError, match=r"td3.hidden_sizes = \[32, 32\] there, \[16, 16\]"):
        networks_from_payload(wider, expected=planner_run)
    # the planner's own search settings are no property of the weights
    tuned = from_dict(RunConfig, {"td3": {"hidden_sizes": [16, 16]},
                                  "planner": {"population": 64, "elites": 8,
                                              "policy_samples": 8}})
    networks_from_payload(own, expected=tuned)


@pytest.mark.parametrize("label, mutate", [
    ("meta", lambda p: p.__setitem__("meta", 5)),
    ("config", lambda p: p.__setitem__("config", [1, 2])),
    ("model", lambda p: p.__setitem__("model", [1])),
    ("last_actor_loss", lambda p: p["agent"].__setitem__("last_actor_loss", "x")),
    ("generator", lambda p: p["agent"].__setitem__("generator", p["agent"]["generator"][:10])),
    ("optimizer", lambda p: p["agent"].__setitem__("actor_optimizer",
                                                   p["agent"]["critic_optimizer"])),
])
def test_networks_from_payload_refuses_malformed_parts_as_invalid_input(label, mutate):
    """These raised TypeError / ValueError / RuntimeError, which ended the planner's loader
    thread and so the planner node."""
    import copy
    _, payload = _small_payload()
    payload = copy.deepcopy(payload)
    mutate(payload)
    with pytest.raises((InvalidInput, ConfigError)):
        networks_from_payload(payload)


@pytest.mark.parametrize("position, velocity, effort, message", [
    ([0.0, 0.0], [0.0, 1e39], [0.0, 0.0], r"velocity of 'pendulum' = 1e\+39: beyond \+-500"),
    ([0.0, 0.0], [1e20, 0.0], [0.0, 0.0], r"velocity of 'rotor' = 1e\+20: beyond \+-300"),
    ([0.0, 1e7], [0.0, 0.0], [0.0, 0.0], r"position of 'pendulum' = 10000000.0: beyond"),
    ([0.0, 0.0], [0.0, 0.0], [1e6, 0.0], r"effort of 'rotor' = 1000000.0: beyond \+-40"),
])
def test_joint_state_values_no_pendulum_can_have_are_refused_naming_them(position, velocity,
                                                                         effort, message):
    """Finite float64 values past float32 (1e39) or past what the fit survives (1e20 rad/s)
    went into D_real and broke or NaN'd every later model fit; one sample is refused now."""
    with pytest.raises(InvalidInput, match=message):
        joint_state_sample(T0, ["rotor", "pendulum"], position, velocity, effort)
    fast = joint_state_sample(T0, ["rotor", "pendulum"], [1.5, 600.0], [29.0, -49.0],
                              [4.0, 0.0])        # a wound-up pendulum at the trip limits
    assert fast.state[1] == 600.0


def test_states_off_the_dt_grid_are_refused_not_joined():
    """A second source 5 ms after each state: 19 ticks gave 38 transitions of 5 and 15 ms,
    and the episode still read complete."""
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0))
    for k in range(20):
        builder.add_sample(_sample(k, [0, 0.1 * k, 0, 0], 1.0))
        if k < 19:
            builder.add_sample(JointSample(T0 + k * DT_NS + 5_000_000,
                                           np.array([0.3, -0.2 * k, 0, 0]), -2.0))
    builder.add_event(EpisodeEvent("end", 0, 19, T0 + 19 * DT_NS))
    (episode,) = builder.pop_finished()
    assert len(episode.transitions) == 19 and episode.complete
    np.testing.assert_allclose([t.next_state[1] - t.state[1] for t in episode.transitions], 0.1)
    assert builder.off_grid_samples == 19 and builder.refused_samples == 19


def test_a_missing_tick_among_off_grid_states_still_reads_missing():
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0))
    builder.add_event(EpisodeEvent("end", 0, 5, T0 + 5 * DT_NS))
    for k in (0, 1, 2, 4, 5):                             # tick 3 lost ...
        builder.add_sample(_sample(k, [0, 0, 0, 0], 1.0))
    builder.add_sample(JointSample(T0 + DT_NS + 7_000_000, np.zeros(4), 1.0))   # ... + a stray
    assert builder.pop_finished() == []                   # 6 stamps, but 5 on the grid
    builder.add_sample(_sample(7, [0, 0, 0, 0], 1.0))
    (episode,) = builder.pop_finished()
    assert episode.missing_ticks == 1 and len(episode.transitions) == 3


def test_a_restarted_schedule_shifts_the_grid_and_is_followed():
    """A stalled sim bridge restarts its schedule: the stamps go on one period apart on a
    shifted grid; those are states, not strays."""
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0))
    stamps = [T0 + k * DT_NS for k in range(5)] + \
        [T0 + 4 * DT_NS + 330_000_000 + k * DT_NS for k in range(5)]   # +16.5 periods
    for stamp in stamps:
        builder.add_sample(JointSample(stamp, np.zeros(4), 1.0))
    builder.add_event(EpisodeEvent("end", 0, 25, stamps[-1]))
    (episode,) = builder.pop_finished(final=True)
    assert len(episode.transitions) == 8 and builder.off_grid_samples == 0


def test_one_far_future_stamp_does_not_make_the_next_episodes_states_old():
    """One state stamped an hour ahead moved the newest time for good: the next episode's
    first state (recorded before its start record, in the previous split) was forgotten as
    more than a second old, and that episode lost a tick."""
    builder = TransitionBuilder(TaskConfig())
    builder.add_event(EpisodeEvent("start", 0, 0, T0))
    for k in range(50):
        builder.add_sample(_sample(k, [0, 0, 0, 0], 1.0))
    builder.add_event(EpisodeEvent("end", 0, 49, T0 + 49 * DT_NS))
    builder.add_sample(JointSample(T0 + 3600 * 10**9, np.zeros(4), 1.0))   # the glitch
    builder.add_sample(_sample(60, [0, 0, 0, 0], 1.0))
    builder.pop_finished()                                  # end of the split
    builder.add_event(EpisodeEvent("start", 1, 60, T0 + 60 * DT_NS))
    for k in range(61, 110):
        builder.add_sample(_sample(k, [0, 0, 0, 0], 1.0))
    builder.add_event(EpisodeEvent("end", 1, 109, T0 + 109 * DT_NS))
    (second,) = builder.pop_finished()
    assert second.complete and len(second.transitions) == 49
    builder.add_sample(JointSample(T0 + 7200 * 10**9, np.zeros(4), 1.0))   # another: counted
    assert builder.lone_samples == 1
    # time that really jumps (a bridge restarted an hour later) is confirmed by its next state
    builder.add_sample(JointSample(T0 + 7200 * 10**9 + DT_NS, np.zeros(4), 1.0))
    assert builder._newest_ns == T0 + 7200 * 10**9 + DT_NS and builder.lone_samples == 1
