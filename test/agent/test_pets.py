"""RT-PETS: the probabilistic ensemble (batching, soft bounds, NLL fit, bootstrap, refusal of a
diverged fit), TS-infinity particles, the CEM planner against brute force, d-step MPC, the
refusal of non-finite predictions, and PETSConfig.

Planner tests use mock ensembles with known dynamics on which ``task.reward`` has a known
optimum: an "integrator" moves the pendulum angle by GAIN * a per step (alpha' = alpha +
GAIN a, the rest still), so a plan is best when it brings alpha to pi (upright) soonest.
"""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from rthcp_core.agent.model import FitDiverged
from rthcp_core.agent.pets import (PETSPlanner, ProbabilisticEnsemble, _returns, bootstrap_indices,
                                   decision_floor_flops, particle_members, plan,
                                   propagate_particles)
from rthcp_core.agent.planner import PlanResult
from rthcp_core.config import ConfigError, PETSConfig, TaskConfig, from_dict
from rthcp_core.system import task as task_fn
from rthcp_core.validation import InvalidInput

TASK = TaskConfig()
GAIN = 1.5
#: a tiny ensemble: the tests check behaviour, not capacity
TINY = PETSConfig(members=3, hidden_units=8, hidden_layers=2, particles=3, horizon=3,
                  population=20, iterations=2, weight_decay=[1e-4])


def _data(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    states = (torch.rand(n, 4, generator=g) * 2 - 1) * torch.tensor([1.0, 3.0, 5.0, 15.0])
    return states, torch.rand(n, generator=g) * 2 - 1


def _perturbed(cfg: PETSConfig = TINY, seed: int = 0) -> ProbabilisticEnsemble:
    """An ensemble with fitted-looking normalisers and distinct, non-trivial members."""
    ensemble = ProbabilisticEnsemble(cfg, seed=seed)
    states, actions = _data(400, seed)
    inputs = torch.cat((task_fn.features(states), actions[:, None]), 1)
    ensemble.set_normalisers(inputs, 0.05 * states + torch.tensor([0.1, -0.2, 0.3, 0.0]))
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in ensemble.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return ensemble


class MockEnsemble:
    """Members with known dynamics: mean s' - s = delta(state, action, member [B, 1]),
    std = std(state, member) (0: deterministic). Records each call's (state, action)."""

    def __init__(self, members: int, delta, std=None) -> None:
        self.members = members
        self.delta = delta
        self.std = std
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []

    def predictor(self):
        member = torch.arange(self.members).reshape(-1, 1)

        def predict(state: torch.Tensor, action: torch.Tensor):
            self.calls.append((state.clone(), action.clone()))
            mean = self.delta(state, action, member)
            std = torch.zeros_like(mean) if self.std is None else self.std(state, member)
            return mean, std

        return predict


def _integrator(members: int = 1) -> MockEnsemble:
    def delta(state, action, member):
        out = torch.zeros_like(state)
        out[..., 1] = GAIN * action
        return out
    return MockEnsemble(members, delta)


def _start(alpha: float) -> np.ndarray:
    return np.array([0.0, alpha, 0.0, 0.0])


def _brute_force(alpha0: float, horizon: int, grid: np.ndarray) -> np.ndarray:
    """The best action sequence on ``grid`` for the integrator, by exhaustive search."""
    best, best_return = None, -math.inf
    for seq in itertools.product(grid, repeat=horizon):
        alpha = alpha0 + GAIN * np.cumsum(seq)
        states = np.stack([np.zeros(horizon), alpha, np.zeros(horizon), np.zeros(horizon)], 1)
        ret = float(task_fn.reward(states, np.asarray(seq)).sum())
        if ret > best_return:
            best, best_return = np.asarray(seq), ret
    return best


# --------------------------------------------------------------------------- the ensemble

def test_batched_members_equal_each_member_evaluated_alone():
    ensemble = _perturbed()
    states, actions = _data(3 * 16, seed=5)
    states, actions = states.reshape(3, 16, 4), actions.reshape(3, 16)   # different rows each
    with torch.no_grad():
        mean, logvar = ensemble.predict(states, actions)
        fast_mean, fast_std = ensemble.predictor()(states, actions)
        for b in range(3):
            h = ensemble.inputs(states[b], actions[b])
            layers = list(zip(ensemble.weights, ensemble.biases))
            for i, (w, bias) in enumerate(layers):
                h = F.linear(h, w[b].t(), bias[b, 0])
                h = F.silu(h) if i < len(layers) - 1 else h
            raw = h[:, 4:]
            lv = ensemble.max_logvar[b, 0] - F.softplus(ensemble.max_logvar[b, 0] - raw)
            lv = ensemble.min_logvar[b, 0] + F.softplus(lv - ensemble.min_logvar[b, 0])
            torch.testing.assert_close(mean[b], h[:, :4] * ensemble.target_std
                                       + ensemble.target_mean)
            torch.testing.assert_close(logvar[b], lv + 2 * torch.log(ensemble.target_std))
    # the planner's folded, fast form is the same function
    torch.testing.assert_close(fast_mean, mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fast_std, torch.exp(0.5 * logvar), rtol=1e-4, atol=1e-7)
    # rows [M, 4] go to every member
    with torch.no_grad():
        every, _ = ensemble.predict(states[0], actions[0])
    torch.testing.assert_close(every[0], mean[0])
    assert not torch.allclose(every[1], mean[0])


def test_log_variance_stays_within_its_soft_bounds():
    ensemble = ProbabilisticEnsemble(TINY, seed=0)
    with torch.no_grad():
        ensemble.max_logvar.fill_(0.5)
        ensemble.min_logvar.fill_(-4.0)
        states, actions = _data(200, seed=2)
        # the bounds are soft: the lower softplus lifts the top by at most log(1 + e^-span)
        top = 0.5 + math.log1p(math.exp(-4.5))
        for raw in (1e4, -1e4, 0.0):
            ensemble.biases[-1][..., 4:] = raw
            _, logvar = ensemble(ensemble.inputs(states, actions).expand(3, -1, -1))
            assert float(logvar.max()) <= top + 1e-6 and float(logvar.min()) >= -4.0
            if raw > 0:
                torch.testing.assert_close(logvar, torch.full_like(logvar, top), atol=1e-4,
                                           rtol=0)
            elif raw < 0:
                torch.testing.assert_close(logvar, torch.full_like(logvar, -4.0), atol=1e-3,
                                           rtol=0)


def _linear_gaussian(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    """s' = s + A (theta_dot, alpha_dot, a) + N(0, diag(NOISE^2)): linear in the rates and
    the action, which the features carry linearly."""
    states, actions = _data(n, seed)
    rates_action = torch.stack((states[:, 2], states[:, 3], actions), 1)
    mean = rates_action @ LINEAR_A.t()
    noise = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed + 7)) * NOISE
    return states, actions, states + mean + noise, mean


LINEAR_A = torch.tensor([[0.02, 0.0, 0.01], [0.0, 0.02, 0.0], [-0.05, 0.0, 0.5],
                         [0.0, 0.01, -0.3]])
NOISE = torch.tensor([0.005, 0.01, 0.05, 0.1])


def test_fit_on_a_linear_gaussian_system_recovers_its_mean_and_noise():
    cfg = PETSConfig(members=2, hidden_units=32, hidden_layers=2, particles=2,
                     weight_decay=[0.0], learning_rate=3e-3, holdout_share=0.1)
    ensemble = ProbabilisticEnsemble(cfg, seed=0)
    states, actions, next_states, _ = _linear_gaussian(3000, seed=0)
    report = ensemble.fit(states, actions, next_states, epochs=100, max_steps=700,
                          generator=torch.Generator().manual_seed(0))
    assert report["steps"] == 700 and report["train_rows"] == 2700
    assert report["loss_last"] < report["loss_first"]
    assert len(report["holdout_mse"]) == 2 and max(report["holdout_mse"]) < 0.1
    test_states, test_actions, _, true_mean = _linear_gaussian(500, seed=11)
    with torch.no_grad():
        mean, logvar = ensemble.predict(test_states, test_actions)
    mean_error = (mean - true_mean).square().mean((0, 1)).sqrt()     # per component
    assert (mean_error < 0.6 * NOISE).all(), (mean_error, NOISE)
    std = torch.exp(0.5 * logvar).mean((0, 1))
    assert ((std / NOISE - 1).abs() < 0.25).all(), (std, NOISE)


def test_bootstrap_indices_are_a_resample_of_their_own_per_member():
    idx = bootstrap_indices(500, 4, torch.Generator().manual_seed(0))
    assert idx.shape == (4, 500) and int(idx.min()) >= 0 and int(idx.max()) < 500
    for a, b in itertools.combinations(range(4), 2):
        assert not torch.equal(idx[a], idx[b])
    for row in idx:                      # with replacement: about 1 - 1/e distinct rows
        assert 0.55 < row.unique().numel() / 500 < 0.72


def test_a_warm_refit_of_the_normalisers_keeps_the_predictions():
    ensemble = _perturbed()
    states, actions = _data(50, seed=9)
    with torch.no_grad():
        before = ensemble.predict(states, actions)
        new_states, new_actions = _data(300, seed=4)
        inputs = torch.cat((task_fn.features(new_states * 2), new_actions[:, None]), 1)
        ensemble.set_normalisers(inputs, 0.3 * new_states - 1.0)
        after = ensemble.predict(states, actions)
    torch.testing.assert_close(after[0], before[0], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(after[1], before[1], rtol=1e-4, atol=1e-4)


def test_a_diverging_fit_raises_and_keeps_the_previous_weights():
    ensemble = ProbabilisticEnsemble(dataclasses.replace(TINY, learning_rate=1e12), seed=0)
    before = {k: v.clone() for k, v in ensemble.state_dict().items()}
    states, actions, next_states, _ = _linear_gaussian(300, seed=1)
    with pytest.raises(FitDiverged, match=r"ensemble fit (step \d+ of 40: loss = |: weights)"):
        ensemble.fit(states, actions, next_states, epochs=40, max_steps=40,
                     generator=torch.Generator().manual_seed(0))
    for k, v in ensemble.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_fit_refuses_non_finite_or_misshapen_data():
    states, actions, next_states, _ = _linear_gaussian(20, seed=1)
    ensemble = ProbabilisticEnsemble(TINY, seed=0)
    bad = next_states.clone()
    bad[3, 2] = float("nan")
    with pytest.raises(InvalidInput, match="next_states contains non-finite"):
        ensemble.fit(states, actions, bad)
    with pytest.raises(InvalidInput, match="states has shape"):
        ensemble.fit(states[:, :3], actions, next_states)


# --------------------------------------------------------------------------- TS-infinity

def test_ts_infinity_keeps_every_particle_on_its_member_and_samples_its_gaussian():
    members, particles = 3, 6

    def delta(state, action, member):              # member b moves theta by b + 1 a step
        out = torch.zeros_like(state)
        out[..., 0] = (member + 1).to(state.dtype)
        return out

    def std(state, member):                         # and alpha_dot with std 0.1 (b + 1)
        out = torch.zeros_like(state)
        out[..., 3] = 0.1 * (member + 1).to(state.dtype)
        return out

    ensemble = MockEnsemble(members, delta, std)
    horizon, n, pending = 20, 4, [0.1, -0.2]
    states = propagate_particles(ensemble, np.zeros(4), np.zeros((horizon, n)), particles,
                                 torch.Generator().manual_seed(0), pending_actions=pending)
    assert states.shape == (horizon, particles, n, 4)
    owner = particle_members(particles, members)
    assert owner.tolist() == [0, 1, 2, 0, 1, 2]
    # theta after the pending steps and t + 1 plan steps: (d + t + 1) (b + 1), every step
    steps = torch.arange(1, horizon + 1).reshape(-1, 1, 1) + len(pending)
    expected = steps * (owner + 1).reshape(1, -1, 1).float()
    torch.testing.assert_close(states[..., 0], expected.expand(horizon, particles, n))
    # alpha_dot increments are that member's Gaussian; its particles draw independently
    increments = states[1:, ..., 3] - states[:-1, ..., 3]                # [H-1, P, N]
    for b in range(members):
        sample = increments[:, owner == b].reshape(-1)
        assert abs(float(sample.std()) / (0.1 * (b + 1)) - 1) < 0.2
    assert not torch.allclose(states[:, 0, :, 3], states[:, 3, :, 3])


def test_a_particle_stops_earning_once_it_crosses_the_rotor_limit():
    horizon = 4
    states = torch.zeros(horizon, 1, 1, 2, 4)
    states[..., 1] = math.pi                              # upright: reward ~1 per step
    states[1:, 0, 0, 1, 0] = 2.5                          # sequence 1 leaves at s_2
    returns, finite = _returns(states, torch.zeros(horizon, 2), TASK)
    r = float(task_fn.reward(states[0, 0, 0, 0], torch.tensor(0.0)))
    # sequence 1: paid for s_1 and for the transition that crossed (s_2), then nothing
    r_out = float(task_fn.reward(states[1, 0, 0, 1], torch.tensor(0.0)))
    torch.testing.assert_close(returns, torch.tensor([4 * r, r + r_out]))
    assert finite.tolist() == [True]


# --------------------------------------------------------------------------- the planner

def _planner_cfg(**overrides) -> PETSConfig:
    base = dict(members=1, particles=1, horizon=2, population=100, iterations=5,
                stop_variance=0.0, hidden_units=8, hidden_layers=2, weight_decay=[0.0])
    return PETSConfig(**{**base, **overrides})


def test_cem_finds_the_plan_a_brute_force_search_finds():
    cfg = _planner_cfg()
    alpha0 = math.pi - 0.9                                  # best: a0 = 0.6, then a1 = 0
    best = _brute_force(alpha0, cfg.horizon, np.linspace(-1, 1, 81))
    np.testing.assert_allclose(best, [0.6, 0.0], atol=1e-9)
    with torch.inference_mode():
        result = plan(_start(alpha0), [], _integrator(), cfg, TASK,
                      torch.Generator().manual_seed(0))
    assert isinstance(result, PlanResult) and result.actions.shape == (2,)
    assert abs(result.actions[0] - best[0]) < 0.05 and abs(result.actions[1] - best[1]) < 0.1
    np.testing.assert_array_equal(result.actions, result.mean)
    # the predicted return is the plan's own, a touch below the optimum's
    alpha = alpha0 + GAIN * np.cumsum(result.actions)
    rollout = np.stack([np.zeros(2), alpha, np.zeros(2), np.zeros(2)], 1)
    assert result.predicted_return == pytest.approx(
        float(task_fn.reward(rollout, result.actions).sum()), rel=1e-5)
    assert result.elite_return <= 2.0


def test_d_step_the_plan_starts_from_the_state_after_the_pending_actions():
    cfg = _planner_cfg()
    model = _integrator()
    pending = [0.2, 0.3]                                   # alpha advances by 1.5 x 0.5
    alpha0 = math.pi - 1.65
    with torch.inference_mode():
        result = plan(_start(alpha0), pending, model, cfg, TASK,
                      torch.Generator().manual_seed(0))
    np.testing.assert_allclose(result.start_state, _start(math.pi - 0.9), atol=1e-6)
    # the first model calls play the pending actions, in order, from s_k ...
    for (state, action), a in zip(model.calls[:2], pending):
        assert torch.all(action == torch.tensor(a, dtype=torch.float32))
    torch.testing.assert_close(model.calls[0][0][..., 1],
                               torch.full((1, 1), alpha0, dtype=torch.float32))
    # ... and every candidate starts where they lead
    torch.testing.assert_close(model.calls[2][0][..., 1],
                               torch.full((1, cfg.population), math.pi - 0.9))
    # so the plan is the brute-force optimum from s_{k+d}, not from s_k (which is a0 = 1)
    assert abs(result.actions[0] - 0.6) < 0.05
    np.testing.assert_allclose(_brute_force(alpha0, 2, np.linspace(-1, 1, 41))[0], 1.0)


def test_plans_stay_in_bounds_and_are_reproducible_with_warm_start():
    cfg = _planner_cfg(horizon=6, population=40, iterations=3)
    results = []
    for _ in range(2):
        planner = PETSPlanner(_integrator(), cfg, TASK, seed=3)
        planner.warmup(2)
        first = planner.plan(_start(0.3), [0.0, 0.5], start_tick=12)
        second = planner.plan(_start(0.4), [0.2, 0.1], start_tick=14)
        results.append((first, second))
        assert np.all(np.abs(first.actions) <= 1.0) and np.all(np.abs(second.actions) <= 1.0)
    for a, b in zip(results[0], results[1]):
        np.testing.assert_array_equal(a.actions, b.actions)
    planner.reset()
    assert planner._previous_mean is None


def test_a_nan_member_is_refused_naming_it():
    ensemble = _perturbed()
    with torch.no_grad():
        ensemble.weights[1][1].fill_(float("nan"))         # member 1 diverged
    with pytest.raises(InvalidInput, match=r"ensemble member\(s\) \[1\] of 3 predicted "
                                           r"non-finite states"):
        PETSPlanner(ensemble, TINY, TASK, seed=0).plan(np.zeros(4), [0.0, 0.1])


def test_an_inf_prediction_late_in_the_horizon_is_refused_too():
    def delta(state, action, member):                     # member 0 blows up past |theta| 3
        out = torch.zeros_like(state)
        out[..., 0] = torch.where((member == 0) & (state[..., 0] > 3.0), math.inf, 1.0)
        return out
    cfg = _planner_cfg(members=2, particles=2, horizon=6)
    with pytest.raises(InvalidInput, match=r"member\(s\) \[0\] of 2"):
        with torch.inference_mode():
            plan(np.zeros(4), [], MockEnsemble(2, delta), cfg, TASK,
                 torch.Generator().manual_seed(0))


def test_non_finite_inputs_are_refused_before_any_work():
    model = _integrator()
    planner = PETSPlanner(model, _planner_cfg(), TASK, seed=0)
    with pytest.raises(InvalidInput, match="state contains non-finite"):
        planner.plan([0.0, float("nan"), 0.0, 0.0], [])
    with pytest.raises(InvalidInput, match="pending_actions contains non-finite"):
        planner.plan(np.zeros(4), [0.0, float("inf")])
    assert model.calls == []


# --------------------------------------------------------------------------- PETSConfig

def test_defaults_are_the_published_settings():
    cfg = PETSConfig()
    assert (cfg.members, cfg.hidden_layers, cfg.hidden_units) == (5, 4, 200)
    assert (cfg.particles, cfg.horizon, cfg.population, cfg.iterations) == (20, 15, 400, 5)
    assert (cfg.elite_share, cfg.elites, cfg.alpha) == (0.1, 40, 0.1)
    assert (cfg.learning_rate, cfg.batch_size) == (1e-3, 256)
    assert cfg.layer_weight_decay() == [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]
    assert cfg.init_std == 0.5 and cfg.stop_variance == 1e-3


@pytest.mark.parametrize("data, message", [
    ({"members": 0}, "PETSConfig.members = 0"),
    ({"hidden_units": -3}, "PETSConfig.hidden_units = -3"),
    ({"particles": 7}, "PETSConfig.particles = 7: must be a multiple of members (5)"),
    ({"horizon": 0}, "PETSConfig.horizon = 0"),
    ({"population": 2.5}, "PETSConfig.population = 2.5"),
    ({"elite_share": 1.5}, "PETSConfig.elite_share = 1.5"),
    ({"elite_share": 0.0}, "PETSConfig.elite_share = 0.0"),
    ({"alpha": 1.0}, "PETSConfig.alpha = 1.0"),
    ({"alpha": -0.1}, "PETSConfig.alpha = -0.1"),
    ({"learning_rate": float("nan")}, "PETSConfig.learning_rate = nan"),
    ({"holdout_share": 1.0}, "PETSConfig.holdout_share = 1.0"),
    ({"weight_decay": [1e-4, 1e-4]}, "PETSConfig.weight_decay = [0.0001, 0.0001]"),
    ({"weight_decay": [-1.0]}, "PETSConfig.weight_decay = [-1.0]"),
    ({"warm_start": 1}, "PETSConfig.warm_start = 1"),
])
def test_bad_values_are_refused_naming_field_and_value(data, message):
    with pytest.raises(ConfigError) as info:
        PETSConfig(**data)
    assert message in str(info.value)


def test_the_config_loads_from_a_mapping_and_the_cpu_preset_is_smaller():
    cfg = from_dict(PETSConfig, {"population": 500, "weight_decay": [1e-4]})
    assert cfg.population == 500 and cfg.layer_weight_decay() == [1e-4] * 5
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['popsize'\]"):
        from_dict(PETSConfig, {"popsize": 500})
    preset = PETSConfig.cpu_preset()
    assert preset.horizon == 15 and preset.iterations == 5
    assert decision_floor_flops(preset, 3) < decision_floor_flops(PETSConfig(), 3) / 100


def test_decision_floor_counts_every_network_row_of_a_decision():
    cfg = _planner_cfg(members=2, particles=4, hidden_units=8, hidden_layers=2, horizon=3,
                       population=10, iterations=2)
    per_row = 7 * 8 + 8 * 8 + 8 * 8                     # inputs -> 8 -> 8 -> (mean, logvar)
    rows = 4 * (2 + 3 * (2 * 10 + 1))                  # pending, candidates and the plan
    assert decision_floor_flops(cfg, pending_steps=2) == per_row * rows
