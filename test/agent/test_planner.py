"""Hybrid CEM planner: optimum recovery, d-step bookkeeping, pi's share, bounds, warm start,
guards, determinism, bf16, termination masking.

Most tests use a toy "clock" model on which task.reward is peaked at a known action sequence:
the next state is (0, pi + GAIN (a - target[k]), k + 1, 0), where the clock k rides in
theta_dot. The pendulum is upright exactly when a = target[k]; the clock only scales the
reward by a constant per step (5e-4 k^2 in the cost), so it does not move the optimum, and
the rotor stays at 0 (never terminated). Feature 4 (theta_dot / 10) tells a toy actor the
clock, so an "oracle" pi can act on the states the model predicts.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from rthcp_core.agent.model import make_model
from rthcp_core.agent.planner import HybridPlanner, PlanResult, _Nets, _score, plan, shifted_mean
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.config import FurutaParams, ModelConfig, PlannerConfig, TaskConfig, TD3Config
from rthcp_core.system import task as task_fn
from rthcp_core.validation import InvalidInput

GAIN = 1.5                   # |GAIN (a - target)| < pi on [-1, 1]: one optimum, no alias
TASK = TaskConfig()


class ClockModel:
    """The toy dynamics above; records every call (state, action, autocast, threads)."""

    def __init__(self, targets) -> None:
        self.targets = torch.as_tensor(targets, dtype=torch.float32)
        self.calls: list[tuple[torch.Tensor, torch.Tensor, bool, int]] = []

    def step(self, state: torch.Tensor, action: torch.Tensor, dim: int = -1) -> torch.Tensor:
        if dim == 0:                        # the planner's columns [4, n]: recorded as rows
            return self.step(state.t(), action).t()
        self.calls.append((state.clone(), action.clone(),
                           torch.is_autocast_enabled("cpu"), torch.get_num_threads()))
        clock = state[:, 2]
        target = self.targets[clock.round().long().clamp(0, len(self.targets) - 1)]
        nxt = torch.zeros(state.shape[0], 4)
        nxt[:, 1] = math.pi + GAIN * (action - target)
        nxt[:, 2] = clock + 1.0
        return nxt


class OracleActor:
    """pi(features) = target[clock] (or a constant); records whether autocast was on."""

    def __init__(self, targets=None, constant: float | None = None) -> None:
        self.targets = None if targets is None else torch.as_tensor(targets, dtype=torch.float32)
        self.constant = constant
        self.autocast: list[bool] = []

    def __call__(self, features: torch.Tensor) -> torch.Tensor:
        self.autocast.append(torch.is_autocast_enabled("cpu"))
        if self.constant is not None:
            return torch.full((features.shape[0], 1), self.constant)
        clock = (features[:, 4] * 10.0).round().long().clamp(0, len(self.targets) - 1)
        return self.targets[clock].unsqueeze(1)


class ConstantCritic:
    def __init__(self, value: float = 0.0) -> None:
        self.value = value

    def __call__(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.full((features.shape[0], 1), self.value)


@dataclasses.dataclass
class ToyAgent:
    actor: OracleActor
    critic1: ConstantCritic = dataclasses.field(default_factory=ConstantCritic)
    critic2: ConstantCritic = dataclasses.field(default_factory=ConstantCritic)


def eager(**fields) -> PlannerConfig:
    """A planner config that plans eagerly: compiling every small test shape would take
    minutes (the compiled path has its own test below)."""
    return PlannerConfig(torch_compile=False, **fields)


def _plan(model, actor, cfg, pending=(0.0, 0.0), seed=0, warm_start_mean=None,
          state=(0.0, math.pi, 0.0, 0.0)) -> PlanResult:
    with torch.inference_mode():
        return plan(np.asarray(state), np.asarray(pending), model, actor, ConstantCritic(),
                    ConstantCritic(), cfg, TASK, torch.Generator().manual_seed(seed),
                    warm_start_mean=warm_start_mean)


def test_recovers_known_optimum() -> None:
    targets = [0.0, 0.0, 0.5, -0.3, 0.8, 0.1, -0.6]       # ticks 0..6; d = 2 pending
    cfg = eager(population=400, policy_samples=20, iterations=6, horizon=5,
                elites=40, init_std=0.6)
    result = _plan(ClockModel(targets), OracleActor(constant=0.0), cfg)
    np.testing.assert_allclose(result.actions, targets[2:], atol=0.05)
    np.testing.assert_allclose(result.mean, targets[2:], atol=0.02)
    assert result.actions.shape == (5,) and result.mean.shape == (5,)
    # upright every step is worth sum_t gamma^t exp(-0.5 * 5e-4 k^2) at most
    bound = sum(0.99 ** t * math.exp(-0.25e-3 * (t + 3) ** 2) for t in range(5))
    assert bound - 0.05 < result.predicted_return <= bound + 1e-5
    assert result.elite_return <= result.predicted_return + 1e-6


def test_start_state_is_the_model_rolled_through_exactly_the_pending_actions() -> None:
    targets = [0.2, -0.4, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0]
    model = ClockModel(targets)
    pending = [0.5, -0.1, 0.3]
    state = (0.1, 0.2, 0.0, 0.0)
    cfg = eager(population=60, policy_samples=10, iterations=2, horizon=4, elites=6)
    result = _plan(model, OracleActor(constant=0.0), cfg, pending=pending, state=state)

    # the first d calls: batch 1, the pending actions in order, chained from s_k
    s = torch.tensor([state], dtype=torch.float32)
    for i, a in enumerate(pending):
        call_state, call_action, _, _ = model.calls[i]
        assert call_state.shape == (1, 4) and call_action.tolist() == pytest.approx([a])
        torch.testing.assert_close(call_state, s)
        s = ClockModel(targets).step(s, torch.tensor([a]))
    np.testing.assert_allclose(result.start_state, s[0].numpy(), atol=1e-6)
    assert result.start_state[2] == pytest.approx(3.0)          # the clock: d ticks passed
    expected_alpha = math.pi + GAIN * (pending[-1] - targets[2])
    assert result.start_state[1] == pytest.approx(expected_alpha, abs=1e-5)
    # every CEM rollout starts from that predicted state
    for call_state, _, _, _ in model.calls[len(pending)::cfg.horizon]:
        torch.testing.assert_close(call_state, s.expand_as(call_state))
    # 1 rollout with pi + 1 re-draw, H steps each, after the d-step prediction
    assert len(model.calls) == len(pending) + cfg.iterations * cfg.horizon
    assert [c[0].shape[0] for c in model.calls[len(pending):]] == \
        [60] * cfg.horizon + [50] * cfg.horizon      # pi's share is not re-rolled


def test_policy_share_comes_from_pi_rolled_through_the_model() -> None:
    targets = [0.0, 0.0, 0.7, 0.9, 0.6, 0.8, 0.75]           # out of the Gaussian's reach
    cfg = eager(population=200, policy_samples=10, iterations=1, horizon=5,
                elites=10, init_std=0.05, min_std=0.01, policy_noise_std=0.1)
    with_pi = _plan(ClockModel(targets), OracleActor(targets), cfg)
    # the noise-free pi rollout is the optimum here: pi acted on the predicted clock
    np.testing.assert_allclose(with_pi.actions, targets[2:], atol=1e-6)
    without_pi = _plan(ClockModel(targets), OracleActor(targets),
                       dataclasses.replace(cfg, policy_samples=0))
    assert np.abs(without_pi.actions - targets[2:]).min() > 0.3
    assert with_pi.predicted_return > without_pi.predicted_return + 1.0


def test_actions_and_mean_respect_the_bounds() -> None:
    targets = [1.7] * 8                                         # optimum beyond a = 1
    cfg = eager(population=200, policy_samples=20, iterations=3, horizon=5,
                elites=20, init_std=1.0)
    result = _plan(ClockModel(targets), OracleActor(constant=3.0), cfg)   # pi out of bounds
    assert np.all(np.abs(result.actions) <= 1.0) and np.all(np.abs(result.mean) <= 1.0)
    np.testing.assert_allclose(result.actions, 1.0)             # the clamped pi rollout


def test_shifted_mean() -> None:
    prev = [0.1, 0.2, 0.3, 0.4, 0.5]
    assert shifted_mean(prev, 2, 5).tolist() == pytest.approx([0.3, 0.4, 0.5, 0.0, 0.0])
    assert shifted_mean(prev, 1, 3).tolist() == pytest.approx([0.2, 0.3, 0.4])
    assert shifted_mean(prev, 5, 5).tolist() == [0.0] * 5
    assert shifted_mean(None, 1, 4).tolist() == [0.0] * 4


def test_warm_start_shifts_the_previous_mean_by_d() -> None:
    targets = [0.0] * 10
    prev = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    # a Gaussian too narrow to move: the plan is the initial mean
    cfg = eager(population=100, policy_samples=0, iterations=1, horizon=5, elites=5,
                init_std=1e-3, min_std=1e-3)
    warm = _plan(ClockModel(targets), OracleActor(constant=0.0), cfg, pending=[0.0, 0.0],
                 warm_start_mean=prev)
    np.testing.assert_allclose(warm.actions, [0.3, 0.4, 0.5, 0.0, 0.0], atol=5e-3)
    cold = _plan(ClockModel(targets), OracleActor(constant=0.0),
                 dataclasses.replace(cfg, warm_start=False), warm_start_mean=prev)
    np.testing.assert_allclose(cold.actions, 0.0, atol=5e-3)


def test_hybrid_planner_carries_the_warm_start_and_generator() -> None:
    targets = [0.3] * 12
    cfg = eager(population=80, policy_samples=8, iterations=2, horizon=5, elites=8)
    planner = HybridPlanner(ClockModel(targets), ToyAgent(OracleActor(constant=0.0)), cfg,
                            TASK, seed=5)
    state, pending = np.array([0.0, 3.0, 0.0, 0.0]), np.array([0.1, 0.2])
    r1, r2 = planner.plan(state, pending), planner.plan(state, pending)

    generator = torch.Generator().manual_seed(5)
    with torch.inference_mode():
        args = (ClockModel(targets), OracleActor(constant=0.0), ConstantCritic(),
                ConstantCritic(), cfg, TASK, generator)
        q1 = plan(state, pending, *args)
        q2 = plan(state, pending, *args, warm_start_mean=q1.mean)
    np.testing.assert_array_equal(r1.actions, q1.actions)
    np.testing.assert_array_equal(r2.actions, q2.actions)
    planner.reset()
    r3 = planner.plan(state, pending)
    with torch.inference_mode():
        q3 = plan(state, pending, *args)
    np.testing.assert_array_equal(r3.actions, q3.actions)


def test_warm_start_follows_the_ticks_between_start_ticks_after_a_late_plan() -> None:
    """d = 2, but the second plan starts 4 ticks after the first (the first was late): its
    warm start is the first plan's mean advanced by 4, not by d."""
    targets = [0.0] * 12
    cfg = eager(population=100, policy_samples=0, iterations=1, horizon=5, elites=5,
                init_std=1e-3, min_std=1e-3)            # the plan is the initial mean
    planner = HybridPlanner(ClockModel(targets), ToyAgent(OracleActor(constant=0.0)), cfg,
                            TASK, seed=0)
    state, pending = np.array([0.0, 3.0, 0.0, 0.0]), np.array([0.0, 0.0])
    planner._previous_mean = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    planner._previous_start_tick = 10
    late = planner.plan(state, pending, start_tick=14)
    np.testing.assert_allclose(late.actions, [0.5, 0.0, 0.0, 0.0, 0.0], atol=5e-3)
    planner._previous_mean = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    on_time = planner.plan(state, pending, start_tick=16)    # 16 - 14 = d
    np.testing.assert_allclose(on_time.actions, [0.3, 0.4, 0.5, 0.0, 0.0], atol=5e-3)
    planner.reset()
    assert planner._previous_start_tick is None


@pytest.mark.parametrize("state, pending, name", [
    ([0.0, float("nan"), 0.0, 0.0], [0.0], "state"),
    ([0.0, 0.0, float("inf"), 0.0], [0.0], "state"),
    ([0.0, 0.0, 0.0, 0.0], [0.1, float("nan")], "pending_actions"),
    ([0.0, 0.0, 0.0, 0.0], [float("-inf")], "pending_actions"),
])
def test_non_finite_input_is_refused_naming_it(state, pending, name) -> None:
    model = ClockModel([0.0] * 8)
    planner = HybridPlanner(model, ToyAgent(OracleActor(constant=0.0)),
                            eager(population=20, policy_samples=2, elites=2), TASK, 0)
    with pytest.raises(InvalidInput, match=name):
        planner.plan(state, pending)
    assert model.calls == []                                    # refused before any work


def test_wrong_shapes_are_refused() -> None:
    planner = HybridPlanner(ClockModel([0.0] * 8), ToyAgent(OracleActor(constant=0.0)),
                            eager(population=20, policy_samples=2, elites=2), TASK, 0)
    with pytest.raises(InvalidInput, match="state"):
        planner.plan([0.0, 0.0, 0.0], [0.0])
    with pytest.raises(InvalidInput, match="pending_actions"):
        planner.plan([0.0] * 4, [[0.0, 0.0]])


def _real_planner(cfg: PlannerConfig, seed: int) -> HybridPlanner:
    model = make_model(ModelConfig(), FurutaParams(), TASK, seed=0)
    torch.nn.init.normal_(model.net[-1].weight, std=0.05,        # a non-trivial residual
                          generator=torch.Generator().manual_seed(1))
    agent = TD3Agent(TD3Config(hidden_sizes=[32, 32]), seed=0)
    return HybridPlanner(model, agent, cfg, TASK, seed)


def test_deterministic_for_a_seed() -> None:
    cfg = eager(population=64, policy_samples=8, iterations=2, horizon=4, elites=8)
    state, pending = np.array([0.1, 0.5, -0.3, 1.0]), np.array([0.2, -0.2])
    a, b, c = _real_planner(cfg, 7), _real_planner(cfg, 7), _real_planner(cfg, 8)
    for _ in range(3):
        ra, rb, rc = a.plan(state, pending), b.plan(state, pending), c.plan(state, pending)
        np.testing.assert_array_equal(ra.actions, rb.actions)
        assert ra.predicted_return == rb.predicted_return
    assert not np.array_equal(ra.actions, rc.actions)


def test_warmup_leaves_no_trace() -> None:
    cfg = eager(population=64, policy_samples=8, iterations=2, horizon=4, elites=8)
    state, pending = np.array([0.1, 0.5, -0.3, 1.0]), np.array([0.2, -0.2])
    warmed, cold = _real_planner(cfg, 4), _real_planner(cfg, 4)
    warmed.warmup(2)
    for _ in range(2):
        np.testing.assert_array_equal(warmed.plan(state, pending).actions,
                                      cold.plan(state, pending).actions)


def test_real_model_start_state_and_outputs() -> None:
    planner = _real_planner(eager(population=64, policy_samples=8, iterations=2,
                                  horizon=5, elites=8), 0)
    state, pending = np.array([0.1, 0.5, -0.3, 1.0]), np.array([0.2, -0.2])
    result = planner.plan(state, pending)
    with torch.inference_mode():
        s = torch.tensor(state[None], dtype=torch.float32)
        for a in pending:
            s = planner.model.step(s, torch.tensor([a], dtype=torch.float32))
    np.testing.assert_allclose(result.start_state, s[0].numpy(), atol=1e-6)
    assert result.actions.shape == (5,) and np.all(np.abs(result.actions) <= 1.0)
    assert np.isfinite([result.predicted_return, result.elite_return]).all()


def test_bfloat16_autocasts_the_networks_only() -> None:
    targets = [0.0, 0.0, 0.7, 0.9, 0.6, 0.8, 0.75]
    model, actor = ClockModel(targets), OracleActor(targets)
    cfg = eager(population=100, policy_samples=10, iterations=2, horizon=5,
                elites=10, dtype="bfloat16")
    result = _plan(model, actor, cfg)
    assert actor.autocast and all(actor.autocast)
    assert not any(autocast for _, _, autocast, _ in model.calls)
    assert result.actions.dtype == np.float64 and np.isfinite(result.actions).all()
    # the real networks under autocast
    real = _real_planner(dataclasses.replace(cfg, population=64, elites=8), 0)
    out = real.plan(np.array([0.1, 0.5, -0.3, 1.0]), np.array([0.2, -0.2]))
    assert np.isfinite(out.actions).all() and np.isfinite(out.predicted_return)


@pytest.mark.parametrize("native", [False, True])
def test_bfloat16_without_native_support_is_warned_about(native, monkeypatch, caplog) -> None:
    # emulated bf16 planned 10 times slower than float32 on an AVX2-only CPU
    from rthcp_core.agent import planner as planner_module
    monkeypatch.setattr(planner_module, "native_bfloat16", lambda: native)
    targets = [0.0] * 7
    with caplog.at_level("WARNING", logger="rthcp_core.agent.planner"):
        HybridPlanner(ClockModel(targets), ToyAgent(OracleActor(targets)),
                      eager(dtype="bfloat16"), TASK, 0)
    assert ("without native bf16" in caplog.text) is not native


def test_set_networks_swaps_what_the_next_plan_uses() -> None:
    a_targets, b_targets = [0.8] * 10, [-0.8] * 10
    cfg = eager(population=100, policy_samples=10, iterations=1, horizon=5,
                elites=10, init_std=0.05, min_std=0.01)
    planner = HybridPlanner(ClockModel(a_targets), ToyAgent(OracleActor(a_targets)), cfg,
                            TASK, 0)
    state, pending = np.array([0.0, math.pi, 0.0, 0.0]), np.array([0.0])
    np.testing.assert_allclose(planner.plan(state, pending).actions, 0.8, atol=1e-6)
    planner.set_networks(ClockModel(b_targets), ToyAgent(OracleActor(b_targets)))
    np.testing.assert_allclose(planner.plan(state, pending).actions, -0.8, atol=1e-6)


def test_planning_threads_are_set_for_the_call_and_restored() -> None:
    model = ClockModel([0.0] * 8)
    torch.set_num_threads(1)
    planner = HybridPlanner(model, ToyAgent(OracleActor(constant=0.0)),
                            eager(population=20, policy_samples=2, elites=2,
                                  threads=2), TASK, 0)
    planner.plan([0.0] * 4, [0.0])
    assert {threads for _, _, _, threads in model.calls} == {2}
    assert torch.get_num_threads() == 1


def test_score_masks_after_the_rotor_limit_and_drops_the_bootstrap() -> None:
    gamma, horizon = 0.9, 3
    upright = [0.0, math.pi, 0.0, 0.0]
    past_limit = [math.pi, math.pi, 0.0, 0.0]                   # cos(theta) = -1 < -0.4
    next_states = torch.tensor([[upright, upright],
                                [upright, past_limit],
                                [upright, upright]])            # [H, n, 4]
    actions = torch.zeros(horizon, 2)
    nets = _Nets(OracleActor(constant=0.0), ConstantCritic(10.0), ConstantCritic(10.0), False)
    discounts = gamma ** torch.arange(horizon, dtype=torch.float32)
    with torch.inference_mode():                       # the planner's layout: [H, 4, n]
        returns = _score(next_states.transpose(1, 2), actions, nets, discounts,
                         gamma ** horizon, TASK)
    r = task_fn.reward(next_states, actions)
    alive = float(sum(gamma ** t * r[t, 0] for t in range(3)) + gamma ** 3 * 10.0)
    crossed = float(r[0, 1] + gamma * r[1, 1])      # paid for the crossing, then nothing
    assert returns.tolist() == pytest.approx([alive, crossed], rel=1e-6)


def test_compiled_plan_matches_eager() -> None:
    """The default path: torch.compile of the whole decision gives eager's decisions."""
    cfg = PlannerConfig(population=64, policy_samples=8, iterations=2, horizon=5, elites=8)
    assert cfg.torch_compile
    compiled, eager_planner = _real_planner(cfg, 3), _real_planner(eager(**{
        f: getattr(cfg, f) for f in ("population", "policy_samples", "iterations",
                                     "horizon", "elites")}), 3)
    state, pending = np.array([0.1, 0.5, -0.3, 1.0]), np.array([0.2, -0.2])
    for _ in range(2):
        a, b = compiled.plan(state, pending), eager_planner.plan(state, pending)
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-4)
        np.testing.assert_allclose(a.start_state, b.start_state, atol=1e-5)
        assert a.predicted_return == pytest.approx(b.predicted_return, rel=1e-4)
    assert compiled.compiled and compiled.compile_error is None


def test_a_failing_compile_falls_back_to_eager_with_the_same_plan(monkeypatch,
                                                                   caplog) -> None:
    def broken_kernel(*args, **kwargs):
        raise RuntimeError("no C++ compiler found (g++)")

    monkeypatch.setattr("rthcp_core.agent.planner.compiled_kernel", lambda: broken_kernel)
    cfg = eager(population=64, policy_samples=8, iterations=2, horizon=4, elites=8)
    failing = _real_planner(dataclasses.replace(cfg, torch_compile=True), 5)
    reference = _real_planner(cfg, 5)
    state, pending = np.array([0.1, 0.5, -0.3, 1.0]), np.array([0.2, -0.2])
    with caplog.at_level("WARNING"):
        first = failing.plan(state, pending)
    assert not failing.compiled and "no C++ compiler" in failing.compile_error
    assert "planning eagerly" in caplog.text
    # the failed attempt consumed no randomness: decisions are the eager planner's
    np.testing.assert_array_equal(first.actions, reference.plan(state, pending).actions)
    np.testing.assert_array_equal(failing.plan(state, pending).actions,
                                  reference.plan(state, pending).actions)
    with pytest.raises(InvalidInput, match="state"):     # bad input is not a compile error
        failing.plan([np.nan] * 4, pending)


class DivergingClockModel(ClockModel):
    """The clock model, but an action above 0.5 sends the state to inf (a diverged model)."""

    def step(self, state: torch.Tensor, action: torch.Tensor, dim: int = -1) -> torch.Tensor:
        if dim == 0:
            return self.step(state.t(), action).t()
        nxt = super().step(state, action)
        return torch.where((action > 0.5)[:, None], torch.full_like(nxt, math.inf), nxt)


def test_a_candidate_whose_rollout_diverges_never_wins() -> None:
    """Its return is NaN; topk ranked NaN above every finite return, so the plan was the
    diverging sequence, the CEM mean turned NaN and predicted_return read NaN."""
    cfg = eager(population=200, policy_samples=10, iterations=3, horizon=4, elites=20,
                init_std=0.8)
    result = _plan(DivergingClockModel([0.0] * 8), OracleActor(constant=0.0), cfg)
    assert (result.actions <= 0.5).all()
    assert math.isfinite(result.predicted_return) and math.isfinite(result.elite_return)
    assert np.isfinite(result.mean).all()


def test_one_cem_decision_matches_the_update_rule_worked_by_hand() -> None:
    """Two CEM iterations on chosen noise, against the rule computed here in float64:
    G = sum_t gamma^t r_t + gamma^H min(Q1, Q2); elites = top K by G; mean and std refit
    with softmax(temperature G) weights, std floored at min_std; the plan is the best
    sequence scored, elite_return the mean G of the last elites."""
    from rthcp_core.agent.planner import _cem
    gamma, temperature, min_std, q1, q2 = 0.9, 10.0, 0.05, 3.0, 5.0
    cfg = eager(population=6, policy_samples=0, iterations=2, horizon=3, elites=3,
                temperature=temperature, init_std=1.0, min_std=min_std, gamma=gamma)
    first = np.array([[0.0, 0.0, 0.30], [0.2, 0.0, 0.31], [-0.3, 0.1, 0.29],
                      [0.5, 0.5, 0.5], [-0.6, 0.4, -0.7], [0.9, -0.8, 0.6]]).T   # [H, P]
    second = torch.randn(3, 6, generator=torch.Generator().manual_seed(3)).double().numpy()
    noise = torch.tensor(np.stack([first, second]), dtype=torch.float32)
    model = ClockModel([0.0] * 10)
    nets = _Nets(OracleActor(constant=0.0), ConstantCritic(q1), ConstantCritic(q2), False)
    with torch.inference_mode():
        best, start, mean, best_return, elite_return = _cem(
            torch.tensor([0.0, math.pi, 0.0, 0.0]), torch.zeros(1), torch.zeros(3), noise,
            torch.zeros(3, 0), model, nets, cfg, TASK)

    def returns(actions: np.ndarray) -> np.ndarray:        # [H, P] from the start state
        g = np.full(actions.shape[1], gamma ** 3 * min(q1, q2))
        for t in range(3):
            s = np.zeros((actions.shape[1], 4))
            s[:, 1], s[:, 2] = math.pi + GAIN * actions[t], 2.0 + t   # clock: d + t + 1
            g += gamma ** t * task_fn.reward(s, actions[t])
        return g

    def refit(actions: np.ndarray, g: np.ndarray):
        top = np.argsort(-g)[:3]
        w = np.exp(temperature * (g[top] - g[top].max()))
        w /= w.sum()
        m = actions[:, top] @ w
        sd = np.maximum(np.sqrt(((actions[:, top] - m[:, None]) ** 2) @ w), min_std)
        return top, m, sd

    g1 = returns(first)
    top1, mean1, std1 = refit(first, g1)
    assert (std1 == min_std).any() and (std1 > min_std).any()     # the floor matters here
    actions2 = np.clip(mean1[:, None] + std1[:, None] * second, -1.0, 1.0)
    # the second iteration re-draws around the refitted distribution (calls 1..3: iter 1)
    np.testing.assert_allclose(np.stack([c[1].numpy() for c in model.calls[4:7]]),
                               actions2, atol=1e-5)
    g2 = returns(actions2)
    top2, mean2, _ = refit(actions2, g2)
    np.testing.assert_allclose(start.numpy(), [0.0, math.pi, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(mean.numpy(), mean2, atol=1e-5)
    winner = (first[:, top1[0]], g1[top1[0]]) if g1.max() >= g2.max() \
        else (actions2[:, top2[0]], g2[top2[0]])
    np.testing.assert_allclose(best.numpy(), winner[0], atol=1e-5)
    assert float(best_return) == pytest.approx(winner[1], abs=1e-5)
    assert float(elite_return) == pytest.approx(g2[top2].mean(), abs=1e-5)
    assert float(elite_return) < float(best_return) - 1e-3       # a mean, not the best


@pytest.mark.parametrize("broken", ["model", "actor", "critic"])
def test_nan_networks_never_yield_a_plan(broken) -> None:
    """With NaN weights every candidate scores NaN, which became DIVERGED_RETURN, and CEM
    returned a random sample: +-4 V plans. The plan is refused instead (no plan: the
    executor plays 0 V), and the planner's warm start is left alone."""
    cfg = eager(population=64, policy_samples=8, iterations=2, horizon=4, elites=8)
    planner = _real_planner(cfg, 0)
    good = planner.plan(np.zeros(4), np.zeros(2))
    net = {"model": planner.model.net, "actor": planner.agent.actor,
           "critic": planner.agent.critic1}[broken]
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(float("nan"))
    with pytest.raises(InvalidInput, match="plan refused: best predicted return = -1000000000"
                                           ".0, every candidate's rollout diverged"):
        planner.plan(np.zeros(4), np.zeros(2))
    np.testing.assert_array_equal(planner._previous_mean, good.mean)
