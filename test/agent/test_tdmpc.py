"""RT-TDMPC: TOLD's structure, the update's losses and masks, the sequence replay, MPPI and
d-step planning (against a mock model with a known reward), refusals, and TDMPCConfig."""
import copy
import dataclasses
import math

import numpy as np
import pytest
import torch

from rthcp_core.agent.tdmpc import (TOLD, SequenceReplay, TDMPCAgent, TDMPCPlanner,
                                    decision_floor_flops, plan)
from rthcp_core.config import ConfigError, TDMPCConfig, from_dict
from rthcp_core.system import task
from rthcp_core.validation import InvalidInput

TINY = TDMPCConfig(latent_dim=6, encoder_hidden=16, mlp_hidden=24, horizon=3, batch_size=32,
                   samples=64, elites=8, iterations=3)


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


def _randomise(*modules: torch.nn.Module, seed: int = 0) -> None:
    """Non-zero heads (TOLD starts R and Q at zero), so every loss term is exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in modules:
            for p in module.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)


def _batch(horizon: int, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"state": torch.randn(batch, 4, generator=g),
            "action": torch.rand(horizon, batch, generator=g) * 2 - 1,
            "reward": torch.rand(horizon, batch, generator=g),
            "next_state": torch.randn(horizon, batch, 4, generator=g),
            "terminated": torch.zeros(horizon, batch),
            "mask": torch.ones(horizon, batch)}


# --------------------------------------------------------------------------- TOLD

def test_told_shapes_and_layer_types():
    model = TOLD(TINY)
    z = model.encode(task.features(torch.randn(5, 4)))
    a = torch.rand(5, 1) * 2 - 1
    z_next, r = model.next(z, a)
    q1, q2 = model.q(z, a)
    assert z.shape == z_next.shape == (5, 6) and r.shape == q1.shape == q2.shape == (5,)
    assert model.pi(z).shape == (5, 1)
    noisy = model.pi(z * 1e3, std=5.0, generator=torch.Generator().manual_seed(0))
    assert bool((noisy.abs() <= 1).all())

    def kinds(net):
        return [type(m).__name__ for m in net]

    for net in (model.encoder, model.dynamics, model.reward, model.policy):
        assert "ELU" in kinds(net) and "LayerNorm" not in kinds(net)
    for net in (model.q1, model.q2):
        assert kinds(net) == ["Linear", "LayerNorm", "Tanh", "Linear", "ELU", "Linear"]
    # TD-MPC's widths at the defaults: latent 50, encoder 256, MLPs 512
    full = TOLD(TDMPCConfig())

    def widths(net):
        return [m.out_features for m in net if isinstance(m, torch.nn.Linear)]

    assert widths(full.encoder) == [256, 50]
    assert widths(full.dynamics) == [512, 512, 50]
    assert widths(full.reward) == widths(full.q1) == [512, 512, 1]
    assert widths(full.policy) == [512, 512, 1]
    # an untrained model predicts no reward and no value
    assert torch.equal(r, torch.zeros(5)) and torch.equal(q1, torch.zeros(5))


def test_decision_floor_counts_the_linear_layers():
    cfg = TINY
    model = TOLD(cfg)

    def macs(net):
        return sum(m.in_features * m.out_features for m in net
                   if isinstance(m, torch.nn.Linear))

    step = macs(model.dynamics) + macs(model.reward)
    terminal = macs(model.policy) + macs(model.q1) + macs(model.q2)
    expected = (macs(model.encoder) + 2 * step
                + cfg.policy_samples * (cfg.horizon * (macs(model.policy) + step) + terminal)
                + cfg.iterations * cfg.samples * (cfg.horizon * step + terminal))
    assert decision_floor_flops(cfg, pending_steps=2) == expected
    assert decision_floor_flops(TDMPCConfig.cpu_preset(), 2) \
        < 0.02 * decision_floor_flops(TDMPCConfig(), 2)


# --------------------------------------------------------------------------- losses

def test_weighted_losses_equal_a_hand_computation():
    cfg = dataclasses.replace(TINY, policy_std=0.0, gamma=0.9)   # no noise: deterministic
    agent = TDMPCAgent(cfg, seed=1)
    m = agent.model
    _randomise(m, agent.encoder_target, agent.q1_target, agent.q2_target)
    batch = _batch(horizon=3, batch=3, seed=2)
    batch["terminated"][1, 1] = 1.0           # sample 1 ends at step 1 ...
    batch["mask"][2, 1] = 0.0                 # ... so its step 2 does not count
    batch["mask"][1:, 2] = 0.0                # sample 2: only step 0 (its episode ended)
    with torch.no_grad():
        total, parts, latents = agent.model_losses(batch)

    expected = {"consistency": 0.0, "reward": 0.0, "value": 0.0}
    with torch.no_grad():
        for b in range(3):
            z = m.encoder(task.features(batch["state"][b]))
            for t in range(3):
                a = batch["action"][t, b].reshape(1)
                s_next = task.features(batch["next_state"][t, b])
                x = torch.cat((z, a))
                q1, q2 = float(m.q1(x)), float(m.q2(x))
                z_pred = m.dynamics(x)
                r_pred = float(m.reward(x))
                z_next = m.encoder(s_next)
                a_next = torch.tanh(m.policy(z_next))
                xn = torch.cat((z_next, a_next))
                q_next = min(float(agent.q1_target(xn)), float(agent.q2_target(xn)))
                r = float(batch["reward"][t, b])
                y = r + 0.9 * (1 - float(batch["terminated"][t, b])) * q_next
                w = 0.5 ** t * float(batch["mask"][t, b])
                expected["consistency"] += w * float(
                    ((z_pred - agent.encoder_target(s_next)) ** 2).mean())
                expected["reward"] += w * (r_pred - r) ** 2
                expected["value"] += w * ((q1 - y) ** 2 + (q2 - y) ** 2)
                z = z_pred
    for key in expected:
        expected[key] /= 3                    # batch mean
        assert float(parts[key]) == pytest.approx(expected[key], rel=1e-5)
    assert float(total) == pytest.approx(2.0 * expected["consistency"]
                                         + 0.5 * expected["reward"]
                                         + 0.1 * expected["value"], rel=1e-5)
    assert latents.shape == (4, 3, 6)


def test_a_terminal_step_stops_the_bootstrap_and_later_steps_do_not_count():
    cfg = dataclasses.replace(TINY, policy_std=0.0, horizon=2)
    agent = TDMPCAgent(cfg, seed=0)
    _randomise(agent.model, agent.q1_target, agent.q2_target)
    batch = _batch(horizon=2, batch=4, seed=3)
    batch["terminated"][0] = 1.0
    batch["mask"][1] = 0.0
    with torch.no_grad():
        _, before, _ = agent.model_losses(batch)
        _randomise(agent.q1_target, agent.q2_target, seed=9)      # another target Q
        _, after, _ = agent.model_losses(batch)
        garbage = {k: v.clone() for k, v in batch.items()}
        garbage["action"][1] = -garbage["action"][1]
        garbage["reward"][1] += 100.0
        garbage["next_state"][1] += 50.0
        _, masked, _ = agent.model_losses(garbage)
        # the control: without the terminal the target Q does matter
        batch["terminated"][0] = 0.0
        _, open_before, _ = agent.model_losses(batch)
        _randomise(agent.q1_target, agent.q2_target, seed=10)
        _, open_after, _ = agent.model_losses(batch)
    for key in before:
        assert float(after[key]) == float(before[key])
        assert float(masked[key]) == pytest.approx(float(before[key]), rel=1e-6)
    assert float(open_after["value"]) != pytest.approx(float(open_before["value"]))


# --------------------------------------------------------------------------- replay

def test_subsequences_never_cross_an_episode_end():
    horizon = 4
    replay = SequenceReplay(capacity=50, horizon=horizon)
    rng = np.random.default_rng(0)
    lengths = [7, 3, 12, 1, 9, 15, 6, 11]     # 64 transitions: the ring wraps
    for ep, length in enumerate(lengths):
        for i in range(length):
            terminal = ep % 2 == 0 and i == length - 1    # even episodes end at the limit
            replay.add([ep, i, 0.0, 0.0], float(rng.uniform(-1, 1)), float(ep), [ep, i + 1, 0, 0],
                       terminal, ep)
    assert len(replay) == 50
    batch = replay.sample(2000, rng)
    mask, state, nxt = batch["mask"].bool(), batch["state"], batch["next_state"]
    assert bool(mask[0].all())
    assert not bool((mask[1:] & ~mask[:-1]).any())               # once cut, cut for good
    for t in range(horizon):
        valid = mask[t]
        assert torch.equal(nxt[t, valid, 0], state[valid, 0])          # the same episode
        assert torch.equal(nxt[t, valid, 1], state[valid, 1] + t + 1)  # consecutive
        # padded steps repeat the last real transition (finite, same episode)
        assert torch.equal(nxt[t, ~valid, 0], state[~valid, 0])
        assert torch.equal(batch["reward"][t], nxt[t, :, 0])
    # nothing after a terminal counts, and windows are cut at every kind of end
    term = batch["terminated"].bool()
    assert not bool((term[:-1] & mask[1:]).any())
    assert bool(term.any()) and bool((~mask).any())
    # the newest transition is never followed by the oldest one (the ring's seam)
    newest = (state[:, 0] == 7) & (state[:, 1] == 10)
    assert bool(newest.any()) and not bool(mask[1, newest].any())


def test_replay_refuses_malformed_transitions():
    replay = SequenceReplay(capacity=10, horizon=3)
    with pytest.raises(InvalidInput, match="next_state"):
        replay.add(np.zeros(4), 0.0, 0.0, [0, 0, math.nan, 0], False, 0)
    with pytest.raises(InvalidInput, match="action"):
        replay.add(np.zeros(4), 1.5, 0.0, np.zeros(4), False, 0)
    with pytest.raises(InvalidInput, match="terminated"):
        replay.add(np.zeros(4), 0.0, 0.0, np.zeros(4), 1, 0)
    with pytest.raises(InvalidInput, match="empty"):
        replay.sample(4, np.random.default_rng(0))
    assert len(replay) == 0


# --------------------------------------------------------------------------- update

def test_target_networks_move_by_tau():
    cfg = dataclasses.replace(TINY, tau=0.1, target_update_every=1)
    agent = TDMPCAgent(cfg, seed=0)
    _randomise(agent.model.q1, agent.model.q2)
    targets = (agent.encoder_target, agent.q1_target, agent.q2_target)
    onlines = (agent.model.encoder, agent.model.q1, agent.model.q2)
    old = [_params(net) for net in targets]
    agent.update(_batch(3, 16, seed=1))
    for target, online, before in zip(targets, onlines, old):
        for new, now, was in zip(target.parameters(), online.parameters(), before):
            assert torch.allclose(new, 0.9 * was + 0.1 * now, atol=1e-6)
    # TD-MPC's default: the targets step every second update
    slow = TDMPCAgent(dataclasses.replace(TINY, target_update_every=2), seed=0)
    first = _params(slow.q1_target)
    slow.update(_batch(3, 16, seed=1))
    assert _same(_params(slow.q1_target), first)
    slow.update(_batch(3, 16, seed=2))
    assert not _same(_params(slow.q1_target), first)


def _toy_replay(horizon: int, episodes: int = 6, length: int = 80) -> SequenceReplay:
    """A damped, driven pendulum-like system paid by the task's reward."""
    replay = SequenceReplay(capacity=episodes * length, horizon=horizon)
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        s = rng.uniform(-1, 1, size=4)
        for _ in range(length):
            a = float(rng.uniform(-1, 1))
            thd = 0.9 * s[2] + a
            ald = s[3] - 0.2 * math.sin(s[1])
            nxt = np.array([s[0] + 0.05 * thd, s[1] + 0.05 * ald, thd, ald])
            replay.add(s, a, float(task.reward(nxt, a)), nxt, False, ep)
            s = nxt
    return replay


def test_updates_reduce_the_consistency_and_reward_losses():
    cfg = dataclasses.replace(TINY, latent_dim=8, encoder_hidden=32, mlp_hidden=32,
                              batch_size=64)
    agent = TDMPCAgent(cfg, seed=0)
    replay = _toy_replay(cfg.horizon)
    rng = np.random.default_rng(1)
    held_out = replay.sample(256, np.random.default_rng(99))
    with torch.no_grad():
        _, before, _ = agent.model_losses(held_out)
    for _ in range(200):
        info = agent.update(replay.sample(cfg.batch_size, rng))
    assert all(math.isfinite(v) for v in info.values())
    with torch.no_grad():
        _, after, _ = agent.model_losses(held_out)
    assert float(after["reward"]) < 0.1 * float(before["reward"])
    assert float(after["consistency"]) < 0.1 * float(before["consistency"])
    assert agent.updates == 200


def test_a_non_finite_loss_raises_and_keeps_the_weights():
    agent = TDMPCAgent(TINY, seed=0)
    batch = _batch(3, 8)
    batch["reward"][1, 2] = math.nan
    weights = _params(agent.model)
    targets = _params(agent.q1_target)
    with pytest.raises(InvalidInput, match="loss is nan"):
        agent.update(batch)
    assert _same(_params(agent.model), weights) and _same(_params(agent.q1_target), targets)
    assert agent.updates == 0
    with pytest.raises(InvalidInput, match="lacks"):
        agent.update({"state": torch.zeros(2, 4)})


def test_checkpoint_round_trip_resumes_identically():
    a = TDMPCAgent(TINY, seed=0)
    a.update(_batch(3, 16, seed=1))
    b = TDMPCAgent(TINY, seed=5)
    b.load_state_dict(copy.deepcopy(a.state_dict()))      # as torch.save / load would
    batch = _batch(3, 16, seed=2)
    assert a.update(batch) == b.update(batch)
    assert _same(_params(a.model), _params(b.model))


# --------------------------------------------------------------------------- planning

class QuadraticLatent:
    """A mock model with a known optimum: z is theta_dot, d(z, a) = z + a,
    R = -scale ((z + a - goal)^2 + 0.5 a^2), Q = -scale q_weight (z - goal)^2, pi = 0."""

    latent_dim = 1

    def __init__(self, goal: float = 0.7, scale: float = 1000.0, q_weight: float = 2.0,
                 reward_nan: bool = False) -> None:
        self.goal, self.scale, self.q_weight, self.reward_nan = goal, scale, q_weight, reward_nan

    def encode(self, features):
        return features[..., 4:5] * 10.0      # the feature is theta_dot / 10

    def next(self, z, action):
        z_next = z + action
        r = -self.scale * ((z_next - self.goal) ** 2 + 0.5 * action ** 2).squeeze(-1)
        return z_next, r * math.nan if self.reward_nan else r

    def q(self, z, action):
        v = -self.scale * self.q_weight * (z - self.goal).squeeze(-1) ** 2
        return v, v + 1.0

    def pi(self, z, std=0.0, generator=None):
        return torch.zeros(z.shape[:-1] + (1,))

    def brute_force(self, z0: float, gamma: float) -> np.ndarray:
        grid = np.linspace(-1, 1, 801)
        a0, a1 = np.meshgrid(grid, grid, indexing="ij")
        z1, z2 = z0 + a0, z0 + a0 + a1
        score = -((z1 - self.goal) ** 2 + 0.5 * a0 ** 2) \
            - gamma * ((z2 - self.goal) ** 2 + 0.5 * a1 ** 2) \
            - gamma ** 2 * self.q_weight * (z2 - self.goal) ** 2
        i, j = np.unravel_index(np.argmax(score), score.shape)
        return np.array([grid[i], grid[j]])


PLAN_CFG = dataclasses.replace(TDMPCConfig(), horizon=2)      # the published MPPI, H = 2


def _plan(model, state, pending, seed=0, **kw):
    with torch.inference_mode():
        return plan(state, pending, model, PLAN_CFG, torch.Generator().manual_seed(seed),
                    std_floor=PLAN_CFG.std_end, **kw)


def test_mppi_picks_what_a_brute_force_search_picks():
    model = QuadraticLatent()
    best = model.brute_force(0.0, PLAN_CFG.gamma)
    assert abs(best[0]) > 0.2                # a non-trivial optimum
    for seed in range(3):
        result = _plan(model, np.zeros(4), np.zeros(0), seed=seed)
        assert result.actions.shape == result.mean.shape == result.std.shape == (2,)
        np.testing.assert_allclose(result.actions, best, atol=0.03)
        np.testing.assert_allclose(result.mean, best, atol=0.03)


def test_d_step_plans_from_the_latent_after_the_pending_actions():
    model = QuadraticLatent()
    state = np.array([0.0, 0.0, 0.1, 0.0])          # z = theta_dot = 0.1
    pending = np.array([0.3, -0.1])                 # then z_{k+2} = 0.3
    result = _plan(model, state, pending)
    np.testing.assert_allclose(result.start_latent, [0.3], atol=1e-6)
    best = model.brute_force(0.3, PLAN_CFG.gamma)
    np.testing.assert_allclose(result.actions, best, atol=0.03)
    assert np.abs(result.actions - model.brute_force(0.1, PLAN_CFG.gamma)).max() > 0.05


def test_warm_start_shifts_the_previous_mean():
    model = QuadraticLatent(scale=0.0)              # every sequence scores the same
    cfg = dataclasses.replace(PLAN_CFG, iterations=1, momentum=0.9)
    with torch.inference_mode():
        result = plan(np.zeros(4), np.zeros(1), model, cfg, torch.Generator().manual_seed(0),
                      std_floor=0.05, warm_start_mean=np.array([0.5, -0.5]))
    # the mean starts at [-0.5, 0] (shifted by d = 1); momentum keeps 0.9 of it
    assert result.mean[0] == pytest.approx(-0.45, abs=0.1)
    assert result.mean[1] == pytest.approx(0.0, abs=0.1)


def test_non_finite_inputs_latents_and_scores_are_refused():
    model = QuadraticLatent()
    with pytest.raises(InvalidInput, match="state"):
        _plan(model, [0, math.nan, 0, 0], np.zeros(2))
    with pytest.raises(InvalidInput, match="pending_actions"):
        _plan(model, np.zeros(4), [0.0, math.inf])
    with pytest.raises(InvalidInput, match="score"):
        _plan(QuadraticLatent(reward_nan=True), np.zeros(4), np.zeros(2))
    agent = TDMPCAgent(TINY, seed=0)
    with torch.no_grad():
        agent.model.encoder[0].weight[0, 0] = math.nan
    with pytest.raises(InvalidInput, match="start latent"):
        TDMPCPlanner(agent, TINY, seed=0).plan(np.zeros(4), np.zeros(2))


def test_planner_seed_phase_schedule_and_determinism():
    agent = TDMPCAgent(TINY, seed=0)
    assert agent.planning_std(0) == 0.5 and agent.planning_std(None) == 0.05
    assert agent.planning_std(12500) == pytest.approx(0.275)
    assert agent.planning_std(10 ** 6) == pytest.approx(0.05)
    a, b = TDMPCPlanner(agent, TINY, seed=3), TDMPCPlanner(agent, TINY, seed=3)
    a.warmup(2)
    state, pending = np.array([0.1, 3.0, 0.0, 1.0]), np.zeros(2)
    first, again = a.plan(state, pending, step=5000, explore=True), \
        b.plan(state, pending, step=5000, explore=True)
    np.testing.assert_array_equal(first.actions, again.actions)
    assert first.actions.shape == (TINY.horizon,) and np.all(np.abs(first.actions) <= 1)
    random = a.plan(state, pending, step=10, explore=True)        # below seed_steps
    assert math.isnan(random.predicted_return) and np.all(np.abs(random.actions) <= 1)
    assert math.isfinite(a.plan(state, pending, step=10).predicted_return)  # evaluation


# --------------------------------------------------------------------------- config

def test_config_defaults_are_the_published_settings():
    published = {
        "latent_dim": 50, "encoder_hidden": 256, "mlp_hidden": 512, "horizon": 5,
        "batch_size": 512, "learning_rate": 1e-3, "grad_clip_norm": 10.0,
        "consistency_coef": 2.0, "reward_coef": 0.5, "value_coef": 0.1, "rho": 0.5,
        "gamma": 0.99, "tau": 0.01, "iterations": 6, "samples": 512, "elites": 64,
        "policy_share": 0.05, "temperature": 0.5, "momentum": 0.1, "std_start": 0.5,
        "std_end": 0.05, "seed_steps": 1000}
    cfg = TDMPCConfig()
    assert {key: getattr(cfg, key) for key in published} == published
    assert cfg.policy_samples == 25
    assert all(f.metadata.get("help") for f in dataclasses.fields(TDMPCConfig))
    preset = TDMPCConfig.cpu_preset()
    assert preset.horizon == 5 and preset.mlp_hidden < cfg.mlp_hidden


@pytest.mark.parametrize("data, message", [
    ({"latent_dim": 0}, "TDMPCConfig.latent_dim = 0"),
    ({"horizon": 2.5}, "TDMPCConfig.horizon = 2.5: must be an integer"),
    ({"rho": 1.5}, "TDMPCConfig.rho = 1.5"),
    ({"gamma": 1.2}, "TDMPCConfig.gamma = 1.2"),
    ({"tau": 0.0}, "TDMPCConfig.tau = 0.0"),
    ({"learning_rate": math.nan}, "TDMPCConfig.learning_rate = nan"),
    ({"momentum": 1.0}, "TDMPCConfig.momentum = 1.0"),
    ({"policy_share": -0.1}, "TDMPCConfig.policy_share = -0.1"),
    ({"elites": 600}, "TDMPCConfig.elites = 600: must be <= samples + pi's trajectories (537)"),
    ({"std_end": 0.6}, "TDMPCConfig.std_end = 0.6: must be <= std_start (0.5)"),
    ({"std_start": 3.0}, "TDMPCConfig.std_start = 3.0: must be <= init_std (2.0)"),
    ({"warm_start": "yes"}, "TDMPCConfig.warm_start = 'yes'"),
])
def test_config_refuses_bad_values_naming_them(data, message):
    with pytest.raises(ConfigError) as info:
        TDMPCConfig(**data)
    assert message in str(info.value)


def test_config_loads_from_a_mapping():
    assert from_dict(TDMPCConfig, {"samples": 256, "momentum": 0}).momentum == 0.0
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(TDMPCConfig, {"sample": 256})
