"""TD3 (Fujimoto et al., 2018): the actor-critic that RT-HCP plans with and refines.

One readable path, top to bottom: the networks, then the agent's act / update. The agent
takes RAW states s = (theta, alpha, theta_dot, alpha_dot) everywhere and builds the policy
features itself (``task.features``), so callers (the learner, the planner's terminal value
min(Q1, Q2), the ROS nodes) can never feed a network unwrapped angles by mistake.

Randomness is owned: the weights are drawn from ``seed`` inside a forked torch RNG (the
global stream is left untouched) and target-policy-smoothing noise comes from the agent's
own ``torch.Generator``, which is checkpointed, so after a resume the agent's updates draw
the noise an uninterrupted run would have (the trainer checkpoints the other streams, so a
resumed run as a whole repeats the uninterrupted one).
"""
from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rthcp_core.config import TD3Config
from rthcp_core.system import task
from rthcp_core.validation import InvalidInput, require_finite

_BATCH_KEYS = ("state", "action", "reward", "next_state", "not_done")


def _mlp(in_dim: int, hidden_sizes: list[int], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden_sizes:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy pi(features) -> normalised action in [-1, 1] (tanh)."""

    def __init__(self, hidden_sizes: list[int]) -> None:
        super().__init__()
        self.net = _mlp(task.FEATURE_DIM, hidden_sizes, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(features))

    def forward_with_preactivation(self, features: torch.Tensor
                                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """(action, pre-tanh activation): the actor loss penalises the second."""
        preactivation = self.net(features)
        return torch.tanh(preactivation), preactivation


class Critic(nn.Module):
    """Q(features, action) -> [B, 1], the action concatenated to the features at the input."""

    def __init__(self, hidden_sizes: list[int]) -> None:
        super().__init__()
        self.net = _mlp(task.FEATURE_DIM + 1, hidden_sizes, 1)

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([features, action], dim=-1))


def _as_states(states: Any) -> torch.Tensor:
    states = torch.as_tensor(states, dtype=torch.float32)
    if states.ndim != 2 or states.shape[1] != 4:
        raise InvalidInput(f"states has shape {tuple(states.shape)}: expected (B, 4)")
    return states


class TD3Agent:
    """Actor, twin critics, their targets and optimisers; one ``update`` is one TD3 step."""

    def __init__(self, cfg: TD3Config, seed: int) -> None:
        self.cfg = cfg
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = Actor(cfg.hidden_sizes)
            self.critic1 = Critic(cfg.hidden_sizes)
            self.critic2 = Critic(cfg.hidden_sizes)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic1_target = copy.deepcopy(self.critic1).requires_grad_(False)
        self.critic2_target = copy.deepcopy(self.critic2).requires_grad_(False)
        # fused Adam: one kernel per step instead of a loop over tensors (~1 ms of ~9 saved)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr,
                                                fused=True)
        self.critic_optimizer = torch.optim.Adam(
            [*self.critic1.parameters(), *self.critic2.parameters()], lr=cfg.critic_lr,
            fused=True)
        # smoothing noise; offset so it is not the same stream as the weight init
        self.generator = torch.Generator().manual_seed(seed + 1_000_003)
        self.updates = 0                        # critic steps taken (drives policy_delay)
        self.last_actor_loss = math.nan         # nan until the first delayed actor step
        # (online, target) parameter pairs, for the polyak step
        self._polyak_online = [p for net in (self.actor, self.critic1, self.critic2)
                               for p in net.parameters()]
        self._polyak_target = [p for net in (self.actor_target, self.critic1_target,
                                             self.critic2_target) for p in net.parameters()]

    # ------------------------------------------------------------------ acting

    def act(self, state: np.ndarray, noise_std: float, rng: np.random.Generator) -> float:
        """Exploration action pi(s) + N(0, noise_std^2), clipped to [-1, 1]."""
        state = np.asarray(state, dtype=float)
        if state.shape != (4,):
            raise InvalidInput(f"state has shape {state.shape}: expected (4,)")
        require_finite("state", state)
        if not (math.isfinite(noise_std) and noise_std >= 0):
            raise InvalidInput(f"noise_std = {noise_std!r}: must be a finite number >= 0")
        action = float(self.policy(torch.as_tensor(state[None], dtype=torch.float32))[0])
        if noise_std > 0:
            action += float(rng.normal(0.0, noise_std))
        return float(np.clip(action, -1.0, 1.0))

    @torch.no_grad()
    def policy(self, states: torch.Tensor) -> torch.Tensor:
        """Deterministic pi(s) for a batch of raw states [B, 4] -> [B]."""
        return self.actor(task.features(_as_states(states))).squeeze(-1)

    @torch.no_grad()
    def value(self, states: torch.Tensor) -> torch.Tensor:
        """min(Q1, Q2)(s, pi(s)) [B]: the planner's terminal value."""
        feats = task.features(_as_states(states))
        action = self.actor(feats)
        return torch.min(self.critic1(feats, action), self.critic2(feats, action)).squeeze(-1)

    def exploration_std(self, step: int) -> float:
        """Exploration noise std, linear from start to end over exploration_decay_steps."""
        if step < 0:
            raise InvalidInput(f"step = {step!r}: must be >= 0")
        cfg = self.cfg
        frac = min(step / cfg.exploration_decay_steps, 1.0)
        return cfg.exploration_noise_start + frac * (cfg.exploration_noise_end
                                                      - cfg.exploration_noise_start)

    # ------------------------------------------------------------------ learning

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One TD3 step: clipped double-Q critic step; every policy_delay-th, actor + polyak."""
        missing = [key for key in _BATCH_KEYS if key not in batch]
        if missing:
            raise InvalidInput(f"batch lacks {missing}; needs {list(_BATCH_KEYS)}")
        cfg = self.cfg
        state, action, reward = batch["state"], batch["action"], batch["reward"]
        feats = task.features(state)
        next_feats = task.features(batch["next_state"])

        with torch.no_grad():
            # target policy smoothing: clipped noise on the target action
            noise = torch.randn(action.shape, generator=self.generator) * cfg.policy_noise
            noise = noise.clamp(-cfg.noise_clip, cfg.noise_clip)
            next_action = (self.actor_target(next_feats) + noise).clamp(-1.0, 1.0)
            next_q = torch.min(self.critic1_target(next_feats, next_action),
                               self.critic2_target(next_feats, next_action))
            target_q = reward + batch["not_done"] * cfg.gamma * next_q

        critic_loss = (F.mse_loss(self.critic1(feats, action), target_q)
                       + F.mse_loss(self.critic2(feats, action), target_q))
        self._require_finite_loss("critic_loss", critic_loss)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        self.updates += 1

        if self.updates % cfg.policy_delay == 0:
            # the critic is only differentiated w.r.t. its input action here
            self.critic1.requires_grad_(False)
            policy_action, preactivation = self.actor.forward_with_preactivation(feats)
            actor_loss = -self.critic1(feats, policy_action).mean()
            self.critic1.requires_grad_(True)
            self._require_finite_loss("actor_loss", actor_loss)
            # a saturated tanh passes the critic's gradient as ~0, and Adam's normalised
            # steps go on pushing outwards on its sign alone: the penalty keeps a way back
            penalty = cfg.actor_preactivation_l2 * preactivation.square().mean()
            self.actor_optimizer.zero_grad(set_to_none=True)
            (actor_loss + penalty).backward()
            self.actor_optimizer.step()
            with torch.no_grad():
                torch._foreach_lerp_(self._polyak_target, self._polyak_online, cfg.tau)
            self.last_actor_loss = actor_loss.item()
        return {"critic_loss": critic_loss.item(), "actor_loss": self.last_actor_loss}

    @staticmethod
    def _require_finite_loss(name: str, loss: torch.Tensor) -> None:
        # refuse before the optimiser step, so a diverged batch never poisons the weights
        if not torch.isfinite(loss):
            raise InvalidInput(f"{name} is {loss.item()}: TD3 diverged or the batch is bad")

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: nets, targets, optimisers, counter and noise RNG."""
        nets = {name: getattr(self, name).state_dict() for name in self._net_names()}
        return {**nets,
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                "updates": self.updates,
                "last_actor_loss": self.last_actor_loss,
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        missing = sorted({*self._net_names(), "actor_optimizer", "critic_optimizer",
                          "updates", "last_actor_loss", "generator"} - set(state))
        if missing:
            raise InvalidInput(f"TD3 state_dict lacks {missing}")
        for name in self._net_names():
            try:
                getattr(self, name).load_state_dict(state[name])
            except RuntimeError as exc:
                raise InvalidInput(f"TD3 state_dict[{name!r}] does not fit hidden_sizes "
                                   f"{self.cfg.hidden_sizes}: {exc}") from None
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.updates = int(state["updates"])
        self.last_actor_loss = float(state["last_actor_loss"])
        self.generator.set_state(state["generator"])

    @staticmethod
    def _net_names() -> tuple[str, ...]:
        return ("actor", "actor_target", "critic1", "critic2", "critic1_target",
                "critic2_target")
