"""RT-TDMPC: TD-MPC (Hansen, Wang and Su, ICML 2022) with the paper's d-step MPC.

The paper's strongest baseline: a purely data-driven latent world model where RT-HCP has a
physics-informed one. Everything here follows the TD-MPC paper's description; the paper
adds early termination (the rotor limit) and the inference-delay handling shared by every
method (d-step MPC).

* **TOLD** (task-oriented latent dynamics): an encoder h maps the policy features of a state
  (``task.features``) to a latent z; a latent dynamics d(z, a) -> z', a reward head
  R(z, a), twin Q heads and a policy pi(z) all act on z. Nothing decodes z back to a
  state: the latent only has to predict rewards and values, not the pendulum.
* **Update** on subsequences of H transitions: z_0 = h(s_0), z_{t+1} = d(z_t, a_t), and
  at each step t, weighted rho^t,

      c_cons * mean((z_{t+1} - h^-(s_{t+1}))^2) + c_rew * (R(z_t, a_t) - r_t)^2
      + c_val * sum_i (Q_i(z_t, a_t) - (r_t + gamma (1 - term_t) min_j Q_j^-(z', pi(z'))))^2

  with z' = h(s_{t+1}) (no gradient) and ^- the Polyak-averaged targets. A terminal
  transition still counts, but nothing is bootstrapped beyond it, and the subsequence's
  later steps are masked out (they belong to no episode). pi then maximises min(Q1, Q2) on
  the detached latents.
* **MPPI** in latent space: Gaussian sequences plus a share rolled out with pi, scored by
  sum_t gamma^t R(z_t, a_t) + gamma^H min(Q1, Q2)(z_H, pi(z_H)), refitted on the
  softmax-weighted elites with momentum; the std floor anneals over training.
* **d-step MPC**: encode s_k, roll d through the d actions still pending (ticks k..k+d-1),
  plan from that latent; the H actions returned are for ticks k+d onwards.

The reward convention is the project's: r_t = task.reward(s_{t+1}, a_t), paid for the
transition, which R(z_t, a_t) predicts. TD-MPC's prioritised replay and its horizon
schedule (1 -> H over the first steps) are left out: sampling is uniform and H fixed.
"""
from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from rthcp_core.agent.planner import shifted_mean, warm_start_shift
from rthcp_core.agent.replay import ReplayBuffer
from rthcp_core.agent.schedule import LearnerCore, require_network_entries
from rthcp_core.config import RunConfig, TDMPCConfig
from rthcp_core.storage.checkpoint import require_finite_tensors
from rthcp_core.system import task
from rthcp_core.validation import InvalidInput, require_finite

log = logging.getLogger(__name__)

#: the Furuta pendulum has one actuator: a normalised voltage
ACTION_DIM = 1
STATE_DIM = 4
_BATCH_KEYS = ("state", "action", "reward", "next_state", "terminated", "mask")


# --------------------------------------------------------------------------- networks

def _mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    """Linear layers with ELU between them (TD-MPC's building block)."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ELU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def _q_head(in_dim: int, hidden: int) -> nn.Sequential:
    """Q(z, a): TD-MPC normalises the first layer (LayerNorm, then tanh), which bounds the
    features the value regression sees however the latent drifts; then ELU as elsewhere."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.Tanh(),
                         nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, 1))


class TOLD(nn.Module):
    """The task-oriented latent dynamics model: h, d, R, Q1, Q2 and pi.

    Weights are orthogonal with zero biases, and the last layers of R and of the Q heads
    start at zero, so an untrained model predicts no reward and no value (the planner's
    first scores are then all alike rather than random).
    """

    def __init__(self, cfg: TDMPCConfig, feature_dim: int = task.FEATURE_DIM,
                 action_dim: int = ACTION_DIM) -> None:
        super().__init__()
        latent, hidden = cfg.latent_dim, cfg.mlp_hidden
        self.latent_dim = latent
        self.action_dim = action_dim
        self.noise_clip = cfg.policy_noise_clip
        self.encoder = _mlp(feature_dim, [cfg.encoder_hidden], latent)
        self.dynamics = _mlp(latent + action_dim, [hidden, hidden], latent)
        self.reward = _mlp(latent + action_dim, [hidden, hidden], 1)
        self.policy = _mlp(latent, [hidden, hidden], action_dim)
        self.q1 = _q_head(latent + action_dim, hidden)
        self.q2 = _q_head(latent + action_dim, hidden)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.orthogonal_(module.weight)
                nn.init.zeros_(module.bias)
        for head in (self.reward, self.q1, self.q2):
            nn.init.zeros_(head[-1].weight)

    def encode(self, features: Tensor) -> Tensor:
        """z = h(features): [..., F] -> [..., L]."""
        return self.encoder(features)

    def next(self, z: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """(d(z, a) [..., L], R(z, a) [...]) for actions [..., A]."""
        x = torch.cat((z, action), dim=-1)
        return self.dynamics(x), self.reward(x).squeeze(-1)

    def q(self, z: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """(Q1, Q2)(z, a), each [...]."""
        x = torch.cat((z, action), dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def pi(self, z: Tensor, std: float = 0.0,
           generator: torch.Generator | None = None) -> Tensor:
        """tanh(pi(z)) [..., A], plus N(0, std^2) noise clipped to +-noise_clip, in [-1, 1].

        TD-MPC adds this small noise wherever pi proposes an action (planning, the TD target,
        the policy loss), so that neither the plan nor the critic leans on one exact action.
        """
        mu = torch.tanh(self.policy(z))
        if std <= 0:
            return mu
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype) * std
        return (mu + noise.clamp_(-self.noise_clip, self.noise_clip)).clamp_(-1.0, 1.0)


class LatentModel(Protocol):
    """What the planner needs of a model (``TOLD``, or a mock in the tests)."""

    latent_dim: int

    def encode(self, features: Tensor) -> Tensor: ...

    def next(self, z: Tensor, action: Tensor) -> tuple[Tensor, Tensor]: ...

    def q(self, z: Tensor, action: Tensor) -> tuple[Tensor, Tensor]: ...

    def pi(self, z: Tensor, std: float = 0.0,
           generator: torch.Generator | None = None) -> Tensor: ...


def decision_floor_flops(cfg: TDMPCConfig, pending_steps: int = 0,
                         feature_dim: int = task.FEATURE_DIM,
                         action_dim: int = ACTION_DIM) -> int:
    """Multiply-adds of the networks' linear layers in one decision (twice that in flops).

    The floor of a decision's cost: the start latent (h, then d and R through the
    ``pending_steps`` pending actions), pi's trajectories (pi, d and R per step, then pi and
    both Q heads at the end) and, per MPPI iteration, the Gaussian samples (d and R per step,
    pi and both Q heads at the end). Element-wise ops and dispatch come on top.
    """
    latent, hidden, inp = cfg.latent_dim, cfg.mlp_hidden, cfg.latent_dim + action_dim

    def mlp2(n_in: int, n_out: int) -> int:
        return n_in * hidden + hidden * hidden + hidden * n_out

    step = mlp2(inp, latent) + mlp2(inp, 1)                       # d and R
    policy = mlp2(latent, action_dim)
    terminal = policy + 2 * mlp2(inp, 1)                           # pi, Q1, Q2
    encoder = feature_dim * cfg.encoder_hidden + cfg.encoder_hidden * latent
    h = cfg.horizon
    return (encoder + pending_steps * step
            + cfg.policy_samples * (h * (policy + step) + terminal)
            + cfg.iterations * cfg.samples * (h * step + terminal))


# --------------------------------------------------------------------------- replay

class SequenceReplay(ReplayBuffer):
    """``replay.ReplayBuffer``'s storage, sampled as subsequences of ``horizon`` transitions.

    The replay buffer samples single transitions; a TD-MPC update needs consecutive ones,
    and knowing where an episode ends. Transitions of an
    episode must be added in order. A subsequence starts at a uniformly drawn transition
    and is cut where its episode ends (a terminal transition, a different episode id next,
    or the newest transition): the steps after the cut get ``mask`` 0 and repeat the last
    real transition, so every sampled value is real data and no step crosses into another
    episode. ``terminated`` is a true terminal (the rotor limit); a time-limit truncation
    is stored as not terminated and only ends the subsequence by the episode id changing.
    """

    def __init__(self, capacity: int, horizon: int, state_dim: int = STATE_DIM) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) \
                or horizon <= 0:
            raise InvalidInput(f"horizon = {horizon!r}: must be a positive integer")
        super().__init__(capacity, state_dim)
        self.horizon = int(horizon)

    def add(self, state: Any, action: float, reward: float, next_state: Any,
            terminated: bool, episode_id: int) -> None:
        """Store one transition; refused whole (InvalidInput, naming the field) if malformed."""
        state = np.asarray(state, dtype=float).reshape(-1)
        next_state = np.asarray(next_state, dtype=float).reshape(-1)
        for name, value in (("state", state), ("next_state", next_state)):
            if value.shape != (self.state_dim,):
                raise InvalidInput(f"{name} has shape {value.shape}: expected "
                                   f"({self.state_dim},)")
            require_finite(name, value)
        for name, value in (("action", action), ("reward", reward)):
            if isinstance(value, bool) or np.ndim(value) != 0:
                raise InvalidInput(f"{name} = {value!r}: must be a number")
            require_finite(name, float(value))
        if abs(float(action)) > 1.0:
            raise InvalidInput(f"action = {float(action)!r}: outside the normalised range "
                               "[-1, 1]")
        if not isinstance(terminated, (bool, np.bool_)):
            raise InvalidInput(f"terminated = {terminated!r}: must be a bool")
        if isinstance(episode_id, bool) or not isinstance(episode_id, (int, np.integer)):
            raise InvalidInput(f"episode_id = {episode_id!r}: must be an integer")
        slot = self._next
        self._state[slot], self._next_state[slot] = state, next_state
        self._action[slot], self._reward[slot] = float(action), float(reward)
        self._terminated[slot], self._episode_id[slot] = bool(terminated), int(episode_id)
        self._next = (slot + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, Tensor]:
        """``batch_size`` subsequences as float32 tensors, time first.

        state [B, 4] (s_0); action, reward, terminated, mask [H, B]; next_state [H, B, 4].
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) \
                or batch_size <= 0:
            raise InvalidInput(f"batch_size = {batch_size!r}: must be a positive integer")
        if self._size == 0:
            raise InvalidInput("cannot sample from an empty replay buffer")
        oldest = (self._next - self._size) % self.capacity
        start = rng.integers(0, self._size, size=batch_size)           # age order
        ages = start[None, :] + np.arange(self.horizon)[:, None]      # [H, B]
        stored = ages < self._size
        slots = (oldest + np.minimum(ages, self._size - 1)) % self.capacity
        follows = stored & (self._episode_id[slots] == self._episode_id[slots[0]])
        follows[1:] &= ~self._terminated[slots[:-1]]                 # nothing after a terminal
        mask = np.cumprod(follows, axis=0).astype(bool)              # mask[0] is always True
        last = slots[mask.sum(0) - 1, np.arange(batch_size)]
        slots = np.where(mask, slots, last[None, :])

        def tensor(array: np.ndarray) -> Tensor:
            return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))

        return {"state": tensor(self._state[slots[0]]),
                "action": tensor(self._action[slots]),
                "reward": tensor(self._reward[slots]),
                "next_state": tensor(self._next_state[slots]),
                "terminated": tensor(self._terminated[slots] & mask),
                "mask": tensor(mask)}


# --------------------------------------------------------------------------- agent

class TDMPCAgent:
    """TOLD, its targets (encoder and Q heads) and optimisers; ``update`` is one TD-MPC step.

    Randomness is owned as in ``td3.TD3Agent``: weights from ``seed`` in a forked torch RNG,
    pi's noise in the update from the agent's own generator.
    """

    def __init__(self, cfg: TDMPCConfig, seed: int, feature_dim: int = task.FEATURE_DIM,
                 action_dim: int = ACTION_DIM) -> None:
        self.cfg = cfg
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.model = TOLD(cfg, feature_dim, action_dim)
        m = self.model
        self.encoder_target = copy.deepcopy(m.encoder).requires_grad_(False)
        self.q1_target = copy.deepcopy(m.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(m.q2).requires_grad_(False)
        self._model_params = [p for net in (m.encoder, m.dynamics, m.reward, m.q1, m.q2)
                              for p in net.parameters()]
        self._policy_params = list(m.policy.parameters())
        self.model_optimizer = torch.optim.Adam(self._model_params, lr=cfg.learning_rate)
        self.pi_optimizer = torch.optim.Adam(self._policy_params, lr=cfg.learning_rate)
        self._polyak_online = [p for net in (m.encoder, m.q1, m.q2) for p in net.parameters()]
        self._polyak_target = [p for net in (self.encoder_target, self.q1_target,
                                             self.q2_target) for p in net.parameters()]
        self.generator = torch.Generator().manual_seed(seed + 1_000_003)
        self.updates = 0

    def planning_std(self, step: int | None) -> float:
        """The MPPI std floor at training ``step``: linear from std_start to std_end over
        std_decay_steps; None (evaluation) is the annealed value."""
        cfg = self.cfg
        if step is None:
            return cfg.std_end
        if step < 0:
            raise InvalidInput(f"step = {step!r}: must be >= 0")
        frac = min(step / cfg.std_decay_steps, 1.0)
        return cfg.std_start + frac * (cfg.std_end - cfg.std_start)

    # ------------------------------------------------------------------ losses

    def model_losses(self, batch: dict[str, Tensor]
                     ) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        """(weighted total, {"consistency", "reward", "value"}, latents z_0..z_H [H+1, B, L]).

        Each part is the batch mean of sum_t rho^t mask_t loss_t; the total weighs them by
        the coefficients. The latents keep their graph (the policy loss detaches them).
        """
        missing = [key for key in _BATCH_KEYS if key not in batch]
        if missing:
            raise InvalidInput(f"batch lacks {missing}; needs {list(_BATCH_KEYS)}")
        cfg, m = self.cfg, self.model
        action = batch["action"].unsqueeze(-1)                          # [H, B, 1]
        reward, mask = batch["reward"], batch["mask"]
        horizon = action.shape[0]
        with torch.no_grad():
            next_features = task.features(batch["next_state"])         # [H, B, F]
            target_latent = self.encoder_target(next_features)
            next_z = m.encode(next_features)
            next_action = m.pi(next_z, cfg.policy_std, self.generator)
            x = torch.cat((next_z, next_action), dim=-1)
            next_q = torch.minimum(self.q1_target(x), self.q2_target(x)).squeeze(-1)
            td_target = reward + cfg.gamma * (1.0 - batch["terminated"]) * next_q
        z = m.encode(task.features(batch["state"]))
        latents = [z]
        consistency = reward_loss = value_loss = torch.zeros(())
        for t in range(horizon):
            weight = cfg.rho ** t * mask[t]
            q1, q2 = m.q(z, action[t])
            z, predicted_reward = m.next(z, action[t])
            latents.append(z)
            consistency = consistency + weight * (z - target_latent[t]).square().mean(-1)
            reward_loss = reward_loss + weight * (predicted_reward - reward[t]).square()
            value_loss = value_loss + weight * ((q1 - td_target[t]).square()
                                                + (q2 - td_target[t]).square())
        parts = {"consistency": consistency.mean(), "reward": reward_loss.mean(),
                 "value": value_loss.mean()}
        total = (cfg.consistency_coef * parts["consistency"] + cfg.reward_coef * parts["reward"]
                 + cfg.value_coef * parts["value"])
        return total, parts, torch.stack(latents)

    def policy_loss(self, latents: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """-sum_t rho^t alive_t min(Q1, Q2)(z_t, pi(z_t)), batch mean, on detached latents.

        z_t for t < H stands for s_t (alive where step t counts); z_H for s_H, alive where
        the last step counts and did not end the episode. Only pi's weights get gradients.
        """
        cfg, m = self.cfg, self.model
        mask = batch["mask"]
        alive = torch.cat((mask, (mask[-1] * (1.0 - batch["terminated"][-1])).unsqueeze(0)))
        weights = cfg.rho ** torch.arange(latents.shape[0], dtype=torch.float32)
        z = latents.detach()
        m.q1.requires_grad_(False)
        m.q2.requires_grad_(False)
        try:
            q1, q2 = m.q(z, m.pi(z, cfg.policy_std, self.generator))
        finally:
            m.q1.requires_grad_(True)
            m.q2.requires_grad_(True)
        return -(weights[:, None] * alive * torch.minimum(q1, q2)).sum(0).mean()

    # ------------------------------------------------------------------ learning

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        """One TD-MPC step: the model on the weighted losses, pi on min Q, then Polyak.

        Both losses and both gradient norms are checked before either optimiser steps, so a
        non-finite one raises InvalidInput naming it with every weight as it was. pi is
        therefore differentiated through the Q heads as they were before this step's model
        update (TD-MPC steps the model first; one step apart, the difference is negligible).
        """
        cfg = self.cfg
        total, parts, latents = self.model_losses(batch)
        for name, value in (("total_loss", total), *((f"{k}_loss", v) for k, v in parts.items())):
            _require_finite_loss(name, value)
        pi_loss = self.policy_loss(latents, batch)
        _require_finite_loss("pi_loss", pi_loss)
        self.model_optimizer.zero_grad(set_to_none=True)
        self.pi_optimizer.zero_grad(set_to_none=True)
        total.backward()
        pi_loss.backward()
        model_norm = nn.utils.clip_grad_norm_(self._model_params, cfg.grad_clip_norm)
        pi_norm = nn.utils.clip_grad_norm_(self._policy_params, cfg.grad_clip_norm)
        _require_finite_loss("model gradient norm", model_norm)
        _require_finite_loss("pi gradient norm", pi_norm)
        self.model_optimizer.step()
        self.pi_optimizer.step()
        self.updates += 1
        if self.updates % cfg.target_update_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._polyak_target, self._polyak_online, cfg.tau)
        return {"total_loss": total.item(), "consistency_loss": parts["consistency"].item(),
                "reward_loss": parts["reward"].item(), "value_loss": parts["value"].item(),
                "pi_loss": pi_loss.item(), "model_grad_norm": model_norm.item(),
                "pi_grad_norm": pi_norm.item()}

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: model, targets, optimisers, counter and noise RNG."""
        return {"model": self.model.state_dict(),
                "encoder_target": self.encoder_target.state_dict(),
                "q1_target": self.q1_target.state_dict(),
                "q2_target": self.q2_target.state_dict(),
                "model_optimizer": self.model_optimizer.state_dict(),
                "pi_optimizer": self.pi_optimizer.state_dict(),
                "updates": self.updates, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        missing = sorted({"model", "encoder_target", "q1_target", "q2_target",
                          "model_optimizer", "pi_optimizer", "updates", "generator"}
                         - set(state))
        if missing:
            raise InvalidInput(f"TD-MPC state_dict lacks {missing}")
        for name in ("model", "encoder_target", "q1_target", "q2_target"):
            try:
                getattr(self, name).load_state_dict(state[name])
            except RuntimeError as exc:
                raise InvalidInput(f"TD-MPC state_dict[{name!r}] does not fit this config's "
                                   f"widths: {exc}") from None
        self.model_optimizer.load_state_dict(state["model_optimizer"])
        self.pi_optimizer.load_state_dict(state["pi_optimizer"])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])


def _require_finite_loss(name: str, value: Tensor) -> None:
    if not bool(torch.isfinite(value)):
        raise InvalidInput(f"{name} is {value.item()}: TD-MPC diverged or the batch is bad "
                           "(no weight was changed)")


# --------------------------------------------------------------------------- planning

@dataclass(frozen=True)
class TDMPCPlanResult:
    """One decision: actions for ticks k+d ... k+d+H-1 and what the planner believed.

    The shape of ``planner.PlanResult`` with the start latent in place of the start state:
    a TOLD latent has no decoder back to a state.
    """

    actions: np.ndarray          # [H] normalised, in [-1, 1]
    start_latent: np.ndarray     # [L] z predicted for tick k+d, where the actions start
    mean: np.ndarray             # [H] final MPPI mean (the next plan's warm start)
    std: np.ndarray              # [H] final MPPI std (exploration noise scale)
    predicted_return: float      # model-predicted score of ``actions``; nan for a random plan
    elite_return: float          # mean score of the last iteration's elites; nan likewise


def start_latent(state: Tensor, pending_actions: Tensor, model: LatentModel) -> Tensor:
    """d-step bookkeeping: z_{k+d} = d rolled from h(s_k) through the pending actions [d]."""
    z = model.encode(task.features(state.reshape(1, STATE_DIM)))
    for i in range(pending_actions.shape[0]):
        z, _ = model.next(z, pending_actions[i:i + 1].reshape(1, 1))
    return z.reshape(-1)


def _score(z0: Tensor, actions: Tensor, model: LatentModel, cfg: TDMPCConfig,
           generator: torch.Generator) -> Tensor:
    """sum_t gamma^t R(z_t, a_t) + gamma^H min(Q1, Q2)(z_H, pi(z_H)) [N] of actions [H, N]."""
    horizon, n = actions.shape
    z = z0.expand(n, z0.shape[0])
    score = torch.zeros(n)
    for t in range(horizon):
        z, r = model.next(z, actions[t].unsqueeze(-1))
        score = score + cfg.gamma ** t * r
    q1, q2 = model.q(z, model.pi(z, cfg.policy_std, generator))
    return score + cfg.gamma ** horizon * torch.minimum(q1, q2)


def _policy_rollouts(z0: Tensor, model: LatentModel, cfg: TDMPCConfig,
                     generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """pi's share: (actions [H, n_pi], scores [n_pi]). It does not depend on the MPPI
    distribution, so it is rolled out and scored once per decision and joins every
    iteration's candidates."""
    n = cfg.policy_samples
    z = z0.expand(n, z0.shape[0])
    actions, score = [], torch.zeros(n)
    for t in range(cfg.horizon):
        action = model.pi(z, cfg.policy_std, generator)
        z, r = model.next(z, action)
        actions.append(action[:, 0])
        score = score + cfg.gamma ** t * r
    q1, q2 = model.q(z, model.pi(z, cfg.policy_std, generator))
    return torch.stack(actions), score + cfg.gamma ** cfg.horizon * torch.minimum(q1, q2)


def _finite_array(name: str, value: Any, size: int | None) -> Tensor:
    """``value`` as float32 [size] ([d] for any d when ``size`` is None), all finite."""
    array = np.asarray(value.detach().cpu().numpy() if isinstance(value, Tensor) else value,
                       dtype=np.float32)
    if array.ndim != 1 or (size is not None and array.shape[0] != size):
        expected = "(d,)" if size is None else f"({size},)"
        raise InvalidInput(f"{name} has shape {array.shape}: expected {expected}")
    require_finite(name, array)
    return torch.from_numpy(array)


def plan(state: Any, pending_actions: Any, model: LatentModel, cfg: TDMPCConfig,
         generator: torch.Generator, std_floor: float, warm_start_mean: Any = None,
         shift: int | None = None, explore: bool = False) -> TDMPCPlanResult:
    """One RT-TDMPC decision (call under ``torch.inference_mode``; ``TDMPCPlanner`` does).

    ``state`` [4] is s_k, ``pending_actions`` [d] the actions the buffer plays at ticks
    k..k+d-1. ``std_floor`` bounds the refitted std from below (``planning_std``). The
    returned sequence is an elite drawn by its softmax weight, as TD-MPC acts: a sequence
    the model actually scored, where the weighted mean of a two-sided elite set (swing left
    or right) may be one no sample scored well. With ``explore`` each action also gets
    N(0, std_t^2) noise from the final std. A non-finite state, pending action, start
    latent or score raises InvalidInput naming it: such a plan never reaches the motor.
    """
    state_t = _finite_array("state", state, STATE_DIM)
    pending_t = _finite_array("pending_actions", pending_actions, None)
    shift = max(pending_t.shape[0], 1) if shift is None else shift
    horizon = cfg.horizon
    z0 = start_latent(state_t, pending_t, model)
    require_finite("start latent", z0)
    mean = shifted_mean(warm_start_mean if cfg.warm_start else None, shift, horizon)
    std = torch.full((horizon,), cfg.init_std)
    if cfg.policy_samples:
        pi_actions, pi_scores = _policy_rollouts(z0, model, cfg, generator)
    else:
        pi_actions, pi_scores = torch.zeros(horizon, 0), torch.zeros(0)
    bad_scores = torch.zeros((), dtype=torch.int64)
    for _ in range(cfg.iterations):
        noise = torch.randn(horizon, cfg.samples, generator=generator)
        sampled = torch.addcmul(mean.unsqueeze(1), std.unsqueeze(1), noise).clamp_(-1.0, 1.0)
        actions = torch.cat((pi_actions, sampled), dim=1)
        scores = torch.cat((pi_scores, _score(z0, sampled, model, cfg, generator)))
        bad_scores = bad_scores + (~torch.isfinite(scores)).sum()
        elite_scores, elite_idx = torch.topk(scores, cfg.elites)
        elite_actions = actions.index_select(1, elite_idx)             # [H, K]
        weights = torch.softmax(cfg.temperature * elite_scores, 0)
        elite_mean = elite_actions @ weights
        std = ((elite_actions - elite_mean.unsqueeze(1)).square() @ weights).sqrt() \
            .clamp(std_floor, cfg.init_std)
        mean = cfg.momentum * mean + (1.0 - cfg.momentum) * elite_mean
    if int(bad_scores):
        raise InvalidInput(f"plan refused: {int(bad_scores)} candidate score(s) are not finite "
                           "(non-finite latent model or networks?)")
    pick = int(torch.multinomial(weights, 1, generator=generator))
    chosen = elite_actions[:, pick]
    if explore:
        chosen = (chosen + std * torch.randn(horizon, generator=generator)).clamp(-1.0, 1.0)
    result = TDMPCPlanResult(
        actions=chosen.numpy().astype(np.float64), start_latent=z0.numpy().astype(np.float64),
        mean=mean.numpy().astype(np.float64), std=std.numpy().astype(np.float64),
        predicted_return=float(elite_scores[pick]), elite_return=float(elite_scores.mean()))
    require_finite("plan actions", result.actions)
    return result


class TDMPCPlanner:
    """The stateful RT-TDMPC planner, in ``planner.HybridPlanner``'s shape.

    Keeps the warm-start mean and the sampling generator between decisions; new weights come
    in with ``set_agent`` between decisions. ``plan(..., step, explore)`` follows TD-MPC's
    acting: uniform random actions while a training step is below ``seed_steps``, then MPPI
    with the std floor of that step, and exploration noise on the plan.
    """

    #: the hybrid planner's compile diagnostics, for callers that report them (eager here)
    compiled = False
    compile_error: str | None = None

    def __init__(self, agent: TDMPCAgent, cfg: TDMPCConfig, seed: int) -> None:
        self.agent = agent
        self.cfg = cfg
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self._previous_mean: np.ndarray | None = None
        self._previous_start_tick: int | None = None

    def set_agent(self, agent: TDMPCAgent) -> None:
        """Plan with these weights from the next decision on."""
        self.agent = agent

    def set_networks(self, model: Any, agent: TDMPCAgent) -> None:
        """The controllers' common call: TD-MPC's networks are all in ``agent``."""
        self.set_agent(agent)

    def reset(self) -> None:
        """Forget the warm start (a new episode: the previous plan says nothing about it)."""
        self._previous_mean = None
        self._previous_start_tick = None

    def warmup(self, pending_steps: int) -> None:
        """One throw-away plan with d = ``pending_steps`` (torch's first calls are slow); the
        generator and the warm start are restored, so results do not depend on it."""
        generator_state = self.generator.get_state()
        self.plan(np.zeros(STATE_DIM), np.zeros(pending_steps))
        self.generator.set_state(generator_state)
        self.reset()

    def plan(self, state: Any, pending_actions: Any, start_tick: int | None = None,
             step: int | None = None, explore: bool = False) -> TDMPCPlanResult:
        """Plan from s_k with the d actions pending; NaN/inf is refused before any work.

        ``start_tick`` (k + d) aligns the warm start with the previous plan's, as in
        ``HybridPlanner.plan``; ``step`` is the training step (None: evaluation, the final
        std floor), ``explore`` whether this is a training episode.
        """
        shift = warm_start_shift(start_tick, self._previous_start_tick)
        with torch.inference_mode():
            if explore and step is not None and step < self.cfg.seed_steps:
                result = self._random_plan(state, pending_actions)
            else:
                result = plan(state, pending_actions, self.agent.model, self.cfg,
                              self.generator, self.agent.planning_std(step),
                              warm_start_mean=self._previous_mean, shift=shift,
                              explore=explore)
        self._previous_mean = result.mean
        self._previous_start_tick = None if start_tick is None else int(start_tick)
        return result

    def _random_plan(self, state: Any, pending_actions: Any) -> TDMPCPlanResult:
        """TD-MPC's seed phase: H uniform actions (the inputs are still checked)."""
        horizon = self.cfg.horizon
        state_t = _finite_array("state", state, STATE_DIM)
        z0 = start_latent(state_t, _finite_array("pending_actions", pending_actions, None),
                          self.agent.model)
        actions = torch.rand(horizon, generator=self.generator) * 2.0 - 1.0
        return TDMPCPlanResult(actions=actions.numpy().astype(np.float64),
                               start_latent=z0.numpy().astype(np.float64),
                               mean=np.zeros(horizon), std=np.full(horizon, self.cfg.init_std),
                               predicted_return=math.nan, elite_return=math.nan)


class TDMPCLearner(LearnerCore):
    """RT-TDMPC learning: once ``tdmpc.seed_steps`` transitions were taken (uniform random
    actions, the planner's seed phase), ``schedule.updates_per_step`` TD-MPC updates after
    every environment step on subsequences of D_real (a ``SequenceReplay``). An update that
    goes non-finite is refused with every weight as it was (counted, logged)."""

    FORMAT = "rthcp-tdmpc-1"

    def __init__(self, config: RunConfig, capacity: int | None = None):
        super().__init__(config, capacity)
        self.agent = TDMPCAgent(config.tdmpc, config.seed)
        self.real = SequenceReplay(self.capacity, config.tdmpc.horizon)

    def after_step(self, step: int) -> int:
        cfg = self.config.tdmpc
        if step < cfg.seed_steps or len(self.real) < cfg.batch_size:
            return 0
        t0 = time.perf_counter()
        done = 0
        for _ in range(self.config.schedule.updates_per_step):
            try:
                losses = self.agent.update(self.real.sample(cfg.batch_size, self.rng))
            except InvalidInput as err:
                self.stats.refused_updates += 1
                log.warning("TD-MPC update refused (%d so far), weights kept: %s",
                            self.stats.refused_updates, err)
                continue
            done += 1
            self.stats.tdmpc_updates += 1
            self.stats.last_model_loss = losses["total_loss"]
            self.stats.last_critic_loss = losses["value_loss"]
            self.stats.last_actor_loss = losses["pi_loss"]
        self.stats.update_seconds += time.perf_counter() - t0
        if done:
            self.stats.version += 1
        return done

    def _network_states(self) -> dict:
        state = self.agent.state_dict()
        require_finite_tensors("agent", state)
        return {"agent": state}

    def _load_network_states(self, payload: dict) -> None:
        require_network_entries(payload, ("agent",))
        self.agent.load_state_dict(payload["agent"])

    def load_payload(self, payload: dict, with_replay: bool = True) -> dict:
        meta = super().load_payload(payload, with_replay)
        if not isinstance(self.real, SequenceReplay):    # restored as a plain buffer
            data = self.real.arrays()
            self.real = SequenceReplay(self.real.capacity, self.config.tdmpc.horizon)
            self.real.add_batch(data["state"], data["action"], data["reward"],
                                data["next_state"], data["terminated"], data["episode_id"])
        return meta
