"""TD3Agent: shapes and bounds, learning, target/delay mechanics, determinism, checkpoints."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from rthcp_core.agent.td3 import Actor, Critic, TD3Agent
from rthcp_core.config import ConfigError, TD3Config
from rthcp_core.system import task
from rthcp_core.validation import InvalidInput

SMALL = TD3Config(hidden_sizes=[64, 64])


def _random_batch(n: int = 64, seed: int = 0, terminal_share: float = 0.2) -> dict:
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(n, 4, generator=g) * torch.tensor([0.5, 3.0, 5.0, 10.0])
    return {"state": states,
            "action": torch.rand(n, 1, generator=g) * 2 - 1,
            "reward": torch.rand(n, 1, generator=g),
            "next_state": states + 0.05 * torch.randn(n, 4, generator=g),
            "not_done": (torch.rand(n, 1, generator=g) > terminal_share).float()}


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


def test_networks_shapes_and_action_bounds():
    actor, critic = Actor([400, 300]), Critic([400, 300])
    feats = task.features(torch.randn(32, 4) * 100)   # extreme rates too
    action = actor(feats * 1e3)                       # far outside the usual scale
    assert action.shape == (32, 1) and bool((action.abs() <= 1).all())
    assert critic(feats, action).shape == (32, 1)
    widths = [m.out_features for m in actor.net if isinstance(m, torch.nn.Linear)]
    assert widths == [400, 300, 1]


def test_agent_policy_value_and_act_shapes():
    agent = TD3Agent(TD3Config(), seed=0)
    states = torch.randn(10, 4)
    assert agent.policy(states).shape == (10,)
    assert agent.value(states).shape == (10,)
    assert not agent.policy(states).requires_grad and not agent.value(states).requires_grad
    rng = np.random.default_rng(0)
    actions = [agent.act(np.array([0.1, 3.0, 0.0, 1.0]), 5.0, rng) for _ in range(50)]
    assert all(isinstance(a, float) and -1.0 <= a <= 1.0 for a in actions)
    assert {-1.0, 1.0} <= set(actions)                # big noise is clipped, not wrapped
    state = np.zeros(4)
    assert agent.act(state, 0.0, rng) == pytest.approx(float(agent.policy(torch.zeros(1, 4))[0]))


def test_value_is_min_of_the_twin_critics_at_the_policy_action():
    agent = TD3Agent(SMALL, seed=3)
    states = torch.randn(16, 4)
    feats = task.features(states)
    with torch.no_grad():
        action = agent.actor(feats)
        expected = torch.min(agent.critic1(feats, action), agent.critic2(feats, action))[:, 0]
    torch.testing.assert_close(agent.value(states), expected)


def test_bad_inputs_are_refused():
    agent = TD3Agent(SMALL, seed=0)
    rng = np.random.default_rng(0)
    with pytest.raises(InvalidInput, match="state contains non-finite"):
        agent.act(np.array([0.0, np.nan, 0.0, 0.0]), 0.1, rng)
    with pytest.raises(InvalidInput, match="state has shape"):
        agent.act(np.zeros(3), 0.1, rng)
    with pytest.raises(InvalidInput, match="noise_std"):
        agent.act(np.zeros(4), -0.1, rng)
    with pytest.raises(InvalidInput, match="states has shape"):
        agent.policy(torch.zeros(4))
    with pytest.raises(InvalidInput, match="not_done"):
        agent.update({k: v for k, v in _random_batch().items() if k != "not_done"})
    with pytest.raises(InvalidInput, match="step"):
        agent.exploration_std(-1)


def test_non_finite_loss_is_refused_before_the_weights_change():
    agent = TD3Agent(SMALL, seed=0)
    batch = _random_batch()
    batch["reward"][5] = float("inf")
    before = _params(agent.critic1)
    with pytest.raises(InvalidInput, match="critic_loss"):
        agent.update(batch)
    assert _same(before, _params(agent.critic1)) and agent.updates == 0


def test_exploration_std_decays_linearly_then_holds():
    agent = TD3Agent(TD3Config(exploration_noise_start=0.5, exploration_noise_end=0.1,
                               exploration_decay_steps=1000), seed=0)
    assert agent.exploration_std(0) == pytest.approx(0.5)
    assert agent.exploration_std(500) == pytest.approx(0.3)
    assert agent.exploration_std(1000) == pytest.approx(0.1)
    assert agent.exploration_std(10**6) == pytest.approx(0.1)


def test_critic_loss_falls_on_a_fixed_batch():
    agent = TD3Agent(SMALL, seed=0)
    batch = _random_batch(128)
    losses = [agent.update(batch)["critic_loss"] for _ in range(300)]
    assert np.mean(losses[-20:]) < 0.2 * losses[0]   # measured: about 0.1


def test_learns_a_one_step_bandit():
    """reward = -(a - 0.3)^2, gamma = 0: the greedy action is 0.3 in every state.

    The young critic is nearly linear in a, so the actor first saturates at a bound and
    comes back once Q has curved. With the pre-tanh penalty (the default) seeds 0-5 all land
    within 0.05 by 400 updates; without it seeds 1-5 did by 500 and seed 0 only by 800
    (measured), so this is TD3's behaviour, not a flake.
    """
    cfg = dataclasses.replace(TD3Config(), gamma=0.0)   # the paper's 400-300 nets
    agent = TD3Agent(cfg, seed=1)
    g = torch.Generator().manual_seed(0)
    for _ in range(500):
        states = torch.randn(64, 4, generator=g)
        actions = torch.rand(64, 1, generator=g) * 2 - 1
        agent.update({"state": states, "action": actions, "reward": -(actions - 0.3) ** 2,
                      "next_state": states, "not_done": torch.ones(64, 1)})
    actions = agent.policy(torch.randn(100, 4, generator=g))
    assert float((actions - 0.3).abs().max()) < 0.1


class _LinearCritic(torch.nn.Module):
    """Q = slope * a: a critic whose gradient says "more" (or "less") everywhere."""

    def __init__(self, slope: float) -> None:
        super().__init__()
        self.slope = slope

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.slope * action


@pytest.mark.parametrize("penalty", [0.0, 1e-3])
def test_an_actor_pushed_into_saturation_comes_back_only_with_the_penalty(penalty):
    """The trap 3 of 13 runs checked fell into: pushed to a bound long enough, tanh passes
    ~0 gradient and the actor stays there when the critic turns; the pre-tanh penalty keeps
    it recoverable (200 actor steps back to the other bound, measured)."""
    cfg = dataclasses.replace(SMALL, policy_delay=1, actor_preactivation_l2=penalty)
    agent = TD3Agent(cfg, seed=0)
    agent.critic1 = _LinearCritic(10.0)
    states = torch.randn(64, 4, generator=torch.Generator().manual_seed(0))
    batch = {"state": states, "action": torch.zeros(64, 1), "reward": torch.zeros(64, 1),
             "next_state": states, "not_done": torch.ones(64, 1)}
    for _ in range(1000):
        agent.update(batch)
    assert float(agent.policy(states).min()) > 0.99          # saturated, either way
    agent.critic1.slope = -10.0
    for _ in range(200):
        agent.update(batch)
    if penalty:
        assert float(agent.policy(states).max()) < -0.99     # followed the critic back
    else:
        assert float(agent.policy(states).min()) > 0.99      # stuck at the old bound


def test_pre_tanh_penalty_config_is_validated():
    with pytest.raises(ConfigError, match="actor_preactivation_l2"):
        TD3Config(actor_preactivation_l2=-1.0)


def test_policy_delay_and_polyak_targets():
    cfg = dataclasses.replace(SMALL, policy_delay=3, tau=0.1)
    agent = TD3Agent(cfg, seed=0)
    batch = _random_batch()
    actor0, targets0 = _params(agent.actor), [_params(agent.actor_target),
                                              _params(agent.critic1_target),
                                              _params(agent.critic2_target)]
    for step in (1, 2):
        out = agent.update(batch)
        assert math.isnan(out["actor_loss"]) and math.isfinite(out["critic_loss"])
        assert _same(actor0, _params(agent.actor)), f"actor moved at update {step}"
        assert _same(targets0[1], _params(agent.critic1_target)), f"target moved at {step}"
    out = agent.update(batch)                                 # the 3rd: delayed step
    assert math.isfinite(out["actor_loss"]) and agent.updates == 3
    assert not _same(actor0, _params(agent.actor))
    for online, target, old in zip((agent.actor, agent.critic1, agent.critic2),
                                   (agent.actor_target, agent.critic1_target,
                                    agent.critic2_target), targets0):
        for p, p_target, p_old in zip(online.parameters(), target.parameters(), old):
            torch.testing.assert_close(p_target, (1 - cfg.tau) * p_old + cfg.tau * p.detach())
    # the critic steps every update, the actor loss is reported from its last step
    assert agent.update(batch)["actor_loss"] == out["actor_loss"]


def test_critic_loss_is_the_clipped_double_q_target_worked_by_hand():
    """y = r + not_done * gamma * min(Q1', Q2')(s', clip(pi'(s') + clip(eps, +-c), +-1)),
    eps ~ N(0, sigma^2) from the agent's generator; loss = MSE(Q1, y) + MSE(Q2, y).
    The online actor is moved away from its target so the two cannot be confused, and
    sigma is large and pi' near 0.6 so both clips act."""
    cfg = dataclasses.replace(SMALL, policy_noise=3.0, noise_clip=0.6, gamma=0.9)
    agent = TD3Agent(cfg, seed=4)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(0.5)
        agent.actor_target.net[-1].bias.add_(0.7)     # pi'(s') ~ 0.6: + 0.6 crosses 1
    batch = _random_batch(seed=2, terminal_share=0.5)
    generator = torch.Generator()
    generator.set_state(agent.generator.get_state())
    with torch.no_grad():
        feats, next_feats = task.features(batch["state"]), task.features(batch["next_state"])
        raw = torch.randn(batch["action"].shape, generator=generator) * 3.0
        assert (raw.abs() > 0.6).any()
        target_action = agent.actor_target(next_feats) + raw.clamp(-0.6, 0.6)
        assert (target_action.abs() > 1.0).any()
        target_action = target_action.clamp(-1.0, 1.0)
        q1t = agent.critic1_target(next_feats, target_action)
        q2t = agent.critic2_target(next_feats, target_action)
        assert not torch.equal(q1t <= q2t, torch.ones_like(q1t, dtype=torch.bool))
        y = batch["reward"] + batch["not_done"] * 0.9 * torch.minimum(q1t, q2t)
        expected = (((agent.critic1(feats, batch["action"]) - y) ** 2).mean()
                    + ((agent.critic2(feats, batch["action"]) - y) ** 2).mean())
    assert 0.0 < float(batch["not_done"].mean()) < 1.0
    assert agent.update(batch)["critic_loss"] == pytest.approx(float(expected), rel=1e-5)


def test_targets_take_no_gradient():
    agent = TD3Agent(SMALL, seed=0)
    agent.update(_random_batch())
    agent.update(_random_batch())
    for net in (agent.actor_target, agent.critic1_target, agent.critic2_target):
        assert all(not p.requires_grad and p.grad is None for p in net.parameters())
    assert all(p.requires_grad for p in agent.critic1.parameters())


def test_same_seed_same_run_different_seed_different_run():
    runs = []
    for seed in (7, 7, 8):
        torch.manual_seed(seed * 100)          # the global stream must not matter
        agent = TD3Agent(SMALL, seed=seed)
        for i in range(4):
            agent.update(_random_batch(seed=i))
        runs.append(_params(agent.actor) + _params(agent.critic2_target))
    assert _same(runs[0], runs[1])
    assert not _same(runs[0], runs[2])


def test_construction_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    TD3Agent(SMALL, seed=5)
    torch.testing.assert_close(torch.rand(3), expected)


def test_state_dict_round_trip_resumes_identically(tmp_path):
    trained = TD3Agent(SMALL, seed=0)
    for i in range(5):
        trained.update(_random_batch(seed=i))
    path = tmp_path / "td3.pt"
    torch.save(trained.state_dict(), path)
    resumed = TD3Agent(SMALL, seed=99)
    resumed.load_state_dict(torch.load(path, weights_only=True))
    states = torch.randn(20, 4)
    torch.testing.assert_close(resumed.policy(states), trained.policy(states), rtol=0, atol=0)
    torch.testing.assert_close(resumed.value(states), trained.value(states), rtol=0, atol=0)
    assert resumed.updates == trained.updates
    assert resumed.last_actor_loss == trained.last_actor_loss and trained.updates % 2 == 1
    # optimiser moments, counter and smoothing-noise stream all carried over
    for i in range(5, 9):
        assert resumed.update(_random_batch(seed=i)) == trained.update(_random_batch(seed=i))
    for a, b in zip((trained.actor, trained.critic1_target), (resumed.actor,
                                                            resumed.critic1_target)):
        assert _same(_params(a), _params(b))


def test_load_state_dict_refuses_other_network_sizes():
    state = TD3Agent(SMALL, seed=0).state_dict()
    with pytest.raises(InvalidInput, match="hidden_sizes"):
        TD3Agent(TD3Config(hidden_sizes=[32, 32]), seed=0).load_state_dict(state)
