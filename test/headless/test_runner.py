"""Delay-MDP runner: d-step bookkeeping, late plans and the hold plan, on the real twin."""
import math

import numpy as np
import pytest

from rthcp_core.config import TaskConfig, TwinConfig
from rthcp_core.headless.runner import DelayMDPRunner, empirical_inference_time, make_runner
from rthcp_core.system import task as task_fn
from rthcp_core.system.twin import FurutaTwinEnv
from rthcp_core.validation import InvalidInput

HORIZON = 5
TASK = TaskConfig(episode_steps=60)


class CodedController:
    """Plans whose actions encode (decision number, index), and records what it was given."""

    def __init__(self):
        self.decisions = []        # (state, pending)

    def reset(self):
        self.resets = getattr(self, "resets", 0) + 1

    def decide(self, state, pending, explore, start_tick=None):
        n = len(self.decisions)
        self.explore = getattr(self, "explore", []) + [explore]
        self.start_ticks = getattr(self, "start_ticks", []) + [start_tick]
        self.decisions.append((np.array(state), list(pending)))
        return np.array([self.code(n, j) for j in range(HORIZON)])

    @staticmethod
    def code(n, j):
        return round(0.01 * (n + 1) + 0.001 * j, 6)


def _run(delay, inference_time=None):
    env = FurutaTwinEnv(TASK, twin=TwinConfig.ideal())
    controller = CodedController()
    runner = DelayMDPRunner(env, controller, delay, TASK.period_s, inference_time)
    result = runner.run_episode(explore=False, seed=0)
    return controller, result


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_plan_decided_at_k_starts_at_k_plus_d(delay):
    controller, result = _run(delay)
    executed = result.actions
    # the first d ticks play the hold plan (0 V) while the first inference runs: no gap
    np.testing.assert_array_equal(executed[:delay], 0.0)
    assert result.gaps == 0
    assert result.steps >= 30
    assert result.decisions == len(controller.decisions) == -(-result.steps // delay)
    for n in range(result.decisions):
        k = n * delay                                   # decision n is taken at tick k
        played = executed[k + delay:k + 2 * delay]
        expected = [CodedController.code(n, j) for j in range(len(played))]
        np.testing.assert_allclose(played, expected)
        # the state it planned from is the one observed at tick k
        np.testing.assert_array_equal(controller.decisions[n][0], result.states[k])


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_pending_actions_are_exactly_the_ones_executed(delay):
    controller, result = _run(delay)
    for n, (_, pending) in enumerate(controller.decisions):
        k = n * delay
        assert len(pending) == delay
        window = result.actions[k:k + delay]
        np.testing.assert_allclose(pending[:len(window)], window)


def test_late_plan_is_covered_by_the_previous_tail():
    """Every other plan takes 3.5 periods with d = 2: the previous plan's tail fills in."""
    times = iter([0.03, 0.07] * 100)
    controller, result = _run(2, inference_time=lambda: next(times))
    assert result.late_plans > 0
    assert result.gaps == 0           # H^p = 5 > the 4 ticks a late plan can leave uncovered
    # decision 1 (tick 2, plans ticks 4..8) arrives at tick 6: ticks 4, 5 play decision 0's
    # tail, and decision 1's actions for them are dropped, not shifted onto ticks 6, 7
    code = CodedController.code
    np.testing.assert_allclose(result.actions[:10], [
        0.0, 0.0, code(0, 0), code(0, 1), code(0, 2), code(0, 3), code(1, 2), code(1, 3),
        code(2, 0), code(2, 1)])
    # and decision 2 (tick 6) predicted from what ticks 6, 7 will really play
    assert controller.decisions[2][1] == pytest.approx([code(1, 2), code(1, 3)])
    # decisions at ticks 0, 2, 6, 8, 12...: each plan's actions start at its tick + d, so
    # the planner can align its warm start (shift 2, then 4 after each late plan)
    assert controller.start_ticks[:6] == [2, 4, 8, 10, 14, 16]
    # the decisions at 6, 12, ... were due at 4, 10, ...: late, as the planner node counts
    assert result.late_decisions == result.decisions // 2


def test_plan_later_than_its_predecessors_tail_plays_fallback_and_counts_gaps():
    controller, result = _run(1, inference_time=lambda: 0.15)   # 7.5 periods, H^p = 5
    assert result.gaps > 0
    assert np.count_nonzero(result.actions == 0.0) >= result.gaps


def test_empirical_inference_time_draws_measured_values():
    rng = np.random.default_rng(0)
    draw = empirical_inference_time([0.01, 0.02], rng)
    assert {draw() for _ in range(50)} == {0.01, 0.02}
    with pytest.raises(ValueError, match="empty"):
        empirical_inference_time([], rng)


def test_make_runner_plays_measured_jitter_only_when_given_samples():
    env = FurutaTwinEnv(TASK, twin=TwinConfig.ideal())
    late = make_runner(env, CodedController(), 1, TASK.period_s, [0.15], seed=0)
    assert late.run_episode(explore=False, seed=0).gaps > 0     # 7.5 periods, H^p = 5
    for samples in (None, []):
        on_time = make_runner(env, CodedController(), 1, TASK.period_s, samples, seed=0)
        result = on_time.run_episode(explore=False, seed=0)
        assert result.gaps == 0 and result.late_plans == 0


def test_each_episode_resets_the_controller():
    controller, _ = _run(1)
    assert controller.resets == 1


def test_delay_below_one_refused():
    with pytest.raises(ValueError, match="delay_steps = 0"):
        DelayMDPRunner(None, CodedController(), 0, 0.02)


def test_transitions_rewards_and_return_are_the_ticks_played():
    env = FurutaTwinEnv(TASK, twin=TwinConfig.ideal())
    controller, seen, steps = CodedController(), [], []
    runner = DelayMDPRunner(env, controller, 2, TASK.period_s)
    result = runner.run_episode(explore=True, seed=0,
                                on_transition=lambda *t: seen.append(t),
                                on_step=lambda: steps.append(1))
    assert set(controller.explore) == {True}
    # the coded actions are all positive: the rotor crosses its limit before the horizon
    assert result.terminated and 0 < result.steps < TASK.episode_steps
    assert len(seen) == len(steps) == result.steps
    for t, (s, a, r, s_next, term) in enumerate(seen):
        np.testing.assert_array_equal(s, result.states[t])
        np.testing.assert_array_equal(s_next, result.states[t + 1])
        assert (a, r, term) == (result.actions[t], result.rewards[t], t == result.steps - 1)
    assert task_fn.terminated(result.states[-1], TASK)
    expected = task_fn.reward(result.states[1:], result.actions)   # r(s_{t+1}, a_t)
    np.testing.assert_allclose(result.rewards, expected, rtol=1e-6)
    assert result.episode_return == pytest.approx(float(np.sum(expected)), rel=1e-6)


def test_the_fallback_action_covers_the_hold_plan_and_gaps():
    env = FurutaTwinEnv(TASK, twin=TwinConfig.ideal())
    runner = DelayMDPRunner(env, CodedController(), 1, TASK.period_s,
                            inference_time=lambda: 0.15, fallback_action=0.3)
    result = runner.run_episode(explore=False, seed=0)
    assert result.actions[0] == 0.3 and result.gaps > 0
    assert np.count_nonzero(result.actions == 0.3) == result.gaps + 1   # + the hold tick


class NaNController(CodedController):
    def decide(self, state, pending, explore, start_tick=None):
        return np.array([0.1, float("nan")])


def test_a_non_finite_plan_is_refused_naming_it():
    env = FurutaTwinEnv(TASK, twin=TwinConfig.ideal())
    with pytest.raises(InvalidInput, match="plan actions"):
        DelayMDPRunner(env, NaNController(), 1, TASK.period_s).run_episode(False, seed=0)
    with pytest.raises(InvalidInput, match="inference-time samples"):
        empirical_inference_time([0.01, float("nan")], np.random.default_rng(0))


@pytest.mark.parametrize("delay", [1, 2, 3, 5])
def test_decisions_follow_one_inference_at_a_time_every_d_ticks(delay):
    """The runner decides with the planner node's DecisionSchedule; whatever the inference
    times, that is: the next decision at max(k + d, the tick the plan arrives at), and late
    exactly when the plan arrived after k + d."""
    rng = np.random.default_rng(delay)
    drawn = []

    def inference_time():
        drawn.append(float(rng.lognormal(math.log(0.02 * delay), 0.8)))
        return drawn[-1]

    controller, result = _run(delay, inference_time=inference_time)
    decided = [tick - delay for tick in controller.start_ticks]
    expected, late, k = [0], [], 0
    for t_i in drawn:
        arrival = k + max(1, math.ceil(t_i / TASK.period_s - 1e-9))
        late.append(arrival > k + delay)       # the next decision waits for this plan
        k = max(k + delay, arrival)
        expected.append(k)
    assert len(drawn) == result.decisions == len(decided)
    assert decided == expected[:-1] and expected[-1] >= result.steps
    # the last plan's successor falls past the episode's end: no decision, late or not
    assert result.late_decisions == sum(late[:-1])
    assert sum(late) > 0 and result.late_plans > 0     # draws did run past d periods
