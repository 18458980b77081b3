"""rthcp_core.graph.transitions: recorded states -> transitions, never across a reset."""
from __future__ import annotations

import numpy as np
import pytest

from rthcp_core.config import TaskConfig
from rthcp_core.graph.transitions import TransitionBuilder
from rthcp_core.messages import EpisodeEvent, JointSample
from rthcp_core.system import task as task_fn

DT_NS = 20_000_000
T0 = 1_700_000_000_000_000_000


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


@pytest.mark.parametrize("gap_periods, joined", [(1.2, True), (1.3, False), (0.7, False),
                                                 (2.0, False)])
def test_a_transition_joins_stamps_one_period_apart_within_a_quarter_period(gap_periods,
                                                                             joined):
    """Stamps within a quarter period of one period apart join; a 1.3 dt gap already breaks
    the chain (not only one over 1.5 dt)."""
    builder = TransitionBuilder(TaskConfig())
    stamps = [T0, T0 + DT_NS, T0 + DT_NS + int(gap_periods * DT_NS)]
    stamps.append(stamps[-1] + DT_NS)
    builder.add_event(EpisodeEvent("start", 0, 0, stamps[0]))
    for stamp in stamps:
        builder.add_sample(JointSample(stamp, np.zeros(4), 1.0))
    builder.add_event(EpisodeEvent("end", 0, 3, stamps[-1]))
    (episode,) = builder.pop_finished(final=True)
    assert len(episode.transitions) == (3 if joined else 2)
