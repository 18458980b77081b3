"""RT-PETS: a probabilistic ensemble planned through by CEM over TS-infinity particles,
with the same d-step MPC as RT-HCP (the paper's probabilistic-model baseline).

PETS (Chua et al., NeurIPS 2018) learns the dynamics as an ensemble of B networks, each a
Gaussian over the state change, s' - s ~ N(mu_b(x), Sigma_b(x)), fitted by Gaussian NLL on
its own bootstrap resample of the data. The ensemble carries two kinds of uncertainty: the
Gaussians the noise of the system (aleatoric), the spread between members what the data
does not pin down (epistemic). Planning keeps both apart with TS-infinity: each of the P
particles of a candidate action sequence is bound to one member for the whole horizon and
samples from that member's Gaussian at every step. A sequence scores the expected sum of
``task.reward`` over the horizon, the mean over its particles; there is no value function,
which is why PETS needs long horizons (the paper's H^p = 15). CEM refits a diagonal
Gaussian over the sequence to its elites with smoothing, and PETS returns the final mean.

The inference-delay handling is RT-HCP's (the paper's d-step MPC): before planning, every
particle is propagated through the d actions already committed for ticks k..k+d-1, so the
plan starts from the predicted distribution of s_{k+d} and its actions are for ticks
k+d onwards. ``plan`` / ``PETSPlanner.plan`` take and return what the hybrid planner's do
(``PlanResult``), so a controller can drive either.

Layout: the members are one batched computation, weights stacked [B, in, out] and each
layer one ``torch.baddbmm`` over inputs [B, rows, in]: member b evaluates the rows of its
own particles, so a decision costs one network pass per step over all P x population rows,
not B of them. A particle keeps its block of rows (its member) from the pending actions to
the end of the horizon: that is TS-infinity.

Refusal: a non-finite prediction means a diverging member; a plan through it is refused
(``InvalidInput`` naming the members) so it never reaches the motor.
"""
from __future__ import annotations

import contextlib
import copy
import logging
import math
import time
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from rthcp_core.agent.model import STATE_DIM, FitDiverged
from rthcp_core.agent.planner import (DIVERGED_RETURN, PlanResult, _checked, shifted_mean,
                                      torch_threads, warm_start_shift)
from rthcp_core.agent.schedule import LearnerCore, require_network_entries
from rthcp_core.config import PETSConfig, RunConfig, TaskConfig
from rthcp_core.storage.checkpoint import require_finite_tensors
from rthcp_core.system import task as task_fn
from rthcp_core.system.task import FEATURE_DIM
from rthcp_core.validation import InvalidInput, require_finite

log = logging.getLogger(__name__)

#: network input: the angle-wrapped task features plus the normalised action
INPUT_DIM = FEATURE_DIM + 1
#: initial soft bounds of the (normalised) log-variance, as PETS: the upper one near the
#: variance of a normalised target, the lower one far below any noise the data shows
MAX_LOGVAR_INIT = 0.5
MIN_LOGVAR_INIT = -10.0
#: an input whose std in the data is below this (constant so far, e.g. the rotor never
#: moved) is only centred: dividing by a tiny std would blow up its first real variation
MIN_INPUT_STD = 1e-6
#: floor of a target's std: a component that never changes must not turn float32
#: round-off into a large normalised loss
MIN_TARGET_STD = 1e-5
#: the CEM samples lie within +-this many (bounded) stds of the mean, as PETS
TRUNCATION = 2.0
#: ``ProbabilisticEnsemble.predictor``'s inputs (cos s, sin s, s, a): input j of
#: (task.features, a) is fast input _FAST_ROWS[j] times _FAST_SCALE[j] (cos theta, sin
#: theta, cos alpha, sin alpha, the scaled rates, the action)
_FAST_INPUTS = 3 * STATE_DIM + 1
_FAST_ROWS = [0, 4, 1, 5, 10, 11, 12]
_FAST_SCALE = torch.cat((torch.ones(4),
                         task_fn.features(torch.tensor([0.0, 0.0, 1.0, 1.0]))[4:6],
                         torch.ones(1)))


# --------------------------------------------------------------------------- the ensemble

#: (state [B, M, 4], action [B, M] in [-1, 1]) -> (mean of s' - s, its std), each [B, M, 4]
#: in state units; row block b is member b's
Predict = Callable[[Tensor, Tensor], "tuple[Tensor, Tensor]"]


class Ensemble(Protocol):
    """What the planner needs of a model: the members' Gaussians over the state change."""

    members: int

    def predictor(self) -> Predict:
        """The members' Gaussians as one function (mean and std of s' - s), valid until the
        weights change: the planner asks once per decision and calls it at every step."""


def bootstrap_indices(n: int, members: int, generator: torch.Generator | None = None) -> Tensor:
    """[members, n] row indices, each row its own resample of range(n) with replacement.

    Every member trains on its own resample, so members disagree where the data is thin:
    the epistemic part of the ensemble's uncertainty."""
    return torch.randint(0, n, (members, n), generator=generator)


class ProbabilisticEnsemble(nn.Module):
    """B Gaussian MLPs over the state change, evaluated as one batched computation.

    Each member maps (features(s), a), normalised by statistics fitted on the data, to the
    mean and log-variance of the normalised s' - s. The log-variance is soft-bounded by two
    learned vectors per member, ``max_logvar`` and ``min_logvar`` (softplus on either side),
    so a member can neither claim certainty it does not have far from the data nor inflate
    its variance to excuse a bad mean; a small loss term keeps the bounds tight.
    """

    def __init__(self, cfg: PETSConfig, seed: int | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.members = cfg.members
        widths = [INPUT_DIM] + [cfg.hidden_units] * cfg.hidden_layers + [2 * STATE_DIM]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        seeded = contextlib.nullcontext() if seed is None \
            else torch.random.fork_rng(devices=[])
        with seeded:
            if seed is not None:
                torch.manual_seed(seed)
            for fan_in, fan_out in zip(widths[:-1], widths[1:]):
                # truncated normal of std 1 / (2 sqrt(fan_in)), as PETS initialises
                weight = torch.empty(cfg.members, fan_in, fan_out)
                std = 1.0 / (2.0 * math.sqrt(fan_in))
                nn.init.trunc_normal_(weight, std=std, a=-2.0 * std, b=2.0 * std)
                self.weights.append(nn.Parameter(weight))
                self.biases.append(nn.Parameter(torch.zeros(cfg.members, 1, fan_out)))
        self.max_logvar = nn.Parameter(torch.full((cfg.members, 1, STATE_DIM), MAX_LOGVAR_INIT))
        self.min_logvar = nn.Parameter(torch.full((cfg.members, 1, STATE_DIM), MIN_LOGVAR_INIT))
        # normalisers, buffers so that checkpoints carry them; the identity until fitted
        self.register_buffer("input_mean", torch.zeros(INPUT_DIM))
        self.register_buffer("input_std", torch.ones(INPUT_DIM))
        self.register_buffer("target_mean", torch.zeros(STATE_DIM))
        self.register_buffer("target_std", torch.ones(STATE_DIM))
        #: completed fits: the first one sets the normalisers without rescaling the layers
        #: (there are no predictions to keep, and PETS's initialisation stays as drawn)
        self.register_buffer("fit_count", torch.zeros((), dtype=torch.int64))

    # ----------------------------------------------------------------- evaluation

    def inputs(self, state: Tensor, action: Tensor) -> Tensor:
        """Normalised network inputs (..., 7) of states (..., 4) and actions (...)."""
        raw = torch.cat((task_fn.features(state), action.clamp(-1.0, 1.0).unsqueeze(-1)), -1)
        return (raw - self.input_mean) / self.input_std

    def forward(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised inputs [B, M, 7] (block b for member b) -> normalised mean and bounded
        log-variance of the state change, each [B, M, 4]."""
        h = inputs
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(bias, h, weight)
            if i < last:
                h = F.silu(h)
        mean, raw_logvar = h.split(STATE_DIM, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw_logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def predict(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Each member's Gaussian over s' - s, in state units.

        ``state`` [B, M, 4] and ``action`` [B, M] give member b the rows of block b (the
        planner's TS-infinity layout); ``state`` [M, 4] and ``action`` [M] are evaluated by
        every member. Returns (mean, log-variance), each [B, M, 4]. The action is clamped
        to [-1, 1]: the motor saturates.
        """
        if state.dim() == 2:
            state = state.expand(self.members, *state.shape)
            action = action.expand(self.members, *action.shape)
        mean, logvar = self(self.inputs(state, action))
        return (mean * self.target_std + self.target_mean,
                logvar + 2.0 * torch.log(self.target_std))

    @torch.no_grad()
    def predictor(self) -> Predict:
        """``predict`` for the planner's inner loop, returning (mean, std) with the
        normalisers folded into the first and last layers (computed here, once per decision,
        instead of at every step).

        The inputs are built as (cos s, sin s, s, a), 13 values of which the first layer
        reads the 7 of (task.features, a) (its other rows are zero): cos and sin of whole
        contiguous states are one fast kernel each, where ``task.features`` takes eight,
        two of them on strided views (ten times slower at these sizes). The std comes out
        of the soft bounds directly: halving the log-variance head and its bounds and using
        softplus with beta = 2 (0.5 softplus(x) = softplus_2(x / 2)) gives log std without
        a separate halving, and the bounds take five kernels, not six. The result equals
        ``predict`` to float32 round-off. Actions must already lie in [-1, 1] (the
        planner's do).
        """
        folded = self.weights[0] / self.input_std[:, None]              # [B, 7, w]
        first_b = self.biases[0] - torch.matmul(self.input_mean / self.input_std,
                                                self.weights[0]).unsqueeze(1)
        first_w = folded.new_zeros(self.members, _FAST_INPUTS, folded.shape[-1])
        first_w[:, _FAST_ROWS] = folded * _FAST_SCALE[:, None]
        last_w, last_b = self.weights[-1].clone(), self.biases[-1].clone()
        last_w[..., :STATE_DIM] *= self.target_std
        last_b[..., :STATE_DIM] = last_b[..., :STATE_DIM] * self.target_std + self.target_mean
        # the log-variance head as log std in state units: 0.5 (raw + 2 log sigma_t)
        log_scale = torch.log(self.target_std)
        last_w[..., STATE_DIM:] *= 0.5
        last_b[..., STATE_DIM:] = 0.5 * last_b[..., STATE_DIM:] + log_scale
        high = 0.5 * self.max_logvar + log_scale                       # bounds of log std
        low = 0.5 * self.min_logvar + log_scale
        span = high - low
        weights = [first_w] + [w.detach() for w in self.weights[1:-1]] + [last_w]
        biases = [first_b] + [b.detach() for b in self.biases[1:-1]] + [last_b]
        hidden = tuple(zip(weights[:-1], biases[:-1]))

        def predict(state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
            h = torch.cat((state.cos(), state.sin(), state, action.unsqueeze(-1)), -1)
            for weight, bias in hidden:
                h = F.silu(torch.baddbmm(bias, h, weight), inplace=True)
            h = torch.baddbmm(last_b, h, last_w)
            mean, raw_log_std = h.split(STATE_DIM, dim=-1)
            # log std = low + sp(high - sp(high - raw) - low), each sp of beta 2 (see above)
            inner = F.softplus(high - raw_log_std, beta=2.0)
            return mean, F.softplus(span - inner, beta=2.0).add_(low).exp_()

        return predict

    def step(self, state: Tensor, action: Tensor, dim: int = -1) -> Tensor:
        """The ensemble's expected next state (the mean of the members' means), so that the
        deterministic evaluations of ``agent.model`` (``multistep_error``) apply to it.

        ``state`` (..., 4) and ``action`` (...); ``dim=0`` takes and returns columns [4, n].
        The planner does not use this: it samples particles (``propagate_particles``).
        """
        if dim == 0:
            return self.step(state.t(), action).t()
        shape = state.shape
        mean, _ = self.predict(state.reshape(-1, STATE_DIM), action.reshape(-1))
        return state + mean.mean(0).reshape(shape)

    # ----------------------------------------------------------------- fitting

    @torch.no_grad()
    def set_normalisers(self, inputs: Tensor, targets: Tensor,
                        keep_predictions: bool = True) -> None:
        """Fit the input and target normalisers to raw inputs [N, 7] and targets [N, 4].

        With ``keep_predictions`` the first layer and the output layer are rescaled so that
        the ensemble's predictions in state units are unchanged: a warm-started refit
        begins from what the previous fit ended with, whatever the new data's statistics.
        """
        in_mean = inputs.mean(0)
        in_std = inputs.std(0) if inputs.shape[0] > 1 else torch.ones(INPUT_DIM)
        in_std = torch.where(in_std < MIN_INPUT_STD, torch.ones_like(in_std), in_std)
        t_mean = targets.mean(0)
        t_std = (targets.std(0) if targets.shape[0] > 1 else torch.ones(STATE_DIM)) \
            .clamp_min(MIN_TARGET_STD)
        if keep_predictions:
            self._rescale_layers(in_mean, in_std, t_mean, t_std)
        self.input_mean.copy_(in_mean)
        self.input_std.copy_(in_std)
        self.target_mean.copy_(t_mean)
        self.target_std.copy_(t_std)

    def _rescale_layers(self, in_mean: Tensor, in_std: Tensor, t_mean: Tensor,
                        t_std: Tensor) -> None:
        """Rescale the first and last layers from the current normalisers to new ones with
        the same predictions in state units (under no_grad, in place)."""
        # first layer: W (x - mu) / sigma + b = W' (x - mu') / sigma' + b'
        first_w, first_b = self.weights[0], self.biases[0]
        first_b += torch.matmul((in_mean - self.input_mean) / self.input_std, first_w) \
            .unsqueeze(1)
        first_w *= (in_std / self.input_std).unsqueeze(1)
        # output layer, mean half: (m sigma_t + mu_t - mu_t') / sigma_t'
        last_w, last_b = self.weights[-1], self.biases[-1]
        ratio = self.target_std / t_std
        last_w[..., :STATE_DIM] *= ratio
        last_b[..., :STATE_DIM] = (last_b[..., :STATE_DIM] * self.target_std
                                   + self.target_mean - t_mean) / t_std
        # log-variance half: shifting it and both bounds by c shifts the bounded value by c
        shift = 2.0 * torch.log(ratio)
        last_b[..., STATE_DIM:] += shift
        self.max_logvar += shift
        self.min_logvar += shift

    def _decay(self) -> Tensor:
        """PETS's L2 term: sum over layers of weight_decay * ||W||^2 / 2 (every member)."""
        return sum(decay * 0.5 * weight.square().sum()
                   for decay, weight in zip(self.cfg.layer_weight_decay(), self.weights))

    def fit(self, states: Any, actions: Any, next_states: Any, *, epochs: int | None = None,
            max_steps: int | None = None,
            generator: torch.Generator | None = None) -> dict[str, Any]:
        """Fit every member on its own bootstrap resample of (s, a, s'), in place.

        Minimises, summed over members, the Gaussian NLL of the normalised state change
        (mean over the batch and the components of (y - mu)^2 / var + log var), plus
        ``logvar_bound_weight * (sum max_logvar - sum min_logvar)`` and the per-layer L2
        ``weight_decay``. Runs min(``max_steps``, ``epochs`` passes) Adam steps of
        ``batch_size`` transitions per member (defaults: the config's ``max_fit_steps``,
        ``fit_epochs``); each epoch reshuffles each member's resample on its own. Adam starts
        afresh each fit; the weights carry over (a warm start). With ``holdout_share`` a
        random share of the rows is kept out and each member's error on it is reported.

        Returns the losses: ``loss_first`` / ``loss_last`` (the NLL term per member, mean
        of the first / last tenth of the steps), ``mse_last`` (normalised squared error of
        the means), ``holdout_mse`` (per member, or None), ``loss_history`` and more. A
        non-finite loss or weight raises ``FitDiverged`` with the weights as before the fit.
        """
        cfg = self.cfg
        states = _rows("states", states, (STATE_DIM,))
        n = states.shape[0]
        actions = _rows("actions", actions, ()) if np.ndim(actions) == 1 \
            else _rows("actions", actions, (1,))[:, 0]
        next_states = _rows("next_states", next_states, (STATE_DIM,))
        if n < 2 or actions.shape[0] != n or next_states.shape[0] != n:
            raise InvalidInput(f"fit data: need N >= 2 rows and the same N everywhere; got "
                               f"states {n}, actions {actions.shape[0]}, "
                               f"next_states {next_states.shape[0]}")
        epochs = cfg.fit_epochs if epochs is None else int(epochs)
        max_steps = cfg.max_fit_steps if max_steps is None else int(max_steps)
        if epochs < 1 or max_steps < 1:
            raise InvalidInput(f"fit: epochs = {epochs}, max_steps = {max_steps}: both >= 1")
        started = time.perf_counter()
        before = {k: v.detach().clone() for k, v in self.state_dict().items()}

        raw_inputs = torch.cat((task_fn.features(states), actions.clamp(-1.0, 1.0)[:, None]), 1)
        raw_targets = next_states - states
        n_holdout = min(int(round(cfg.holdout_share * n)), n - 1)
        rows = torch.randperm(n, generator=generator) if n_holdout else torch.arange(n)
        train, holdout = rows[n_holdout:], rows[:n_holdout]
        n_train = train.shape[0]
        self.set_normalisers(raw_inputs[train], raw_targets[train],
                             keep_predictions=bool(self.fit_count))
        with torch.no_grad():
            x = (raw_inputs - self.input_mean) / self.input_std
            y = (raw_targets - self.target_mean) / self.target_std
        resample = train[bootstrap_indices(n_train, self.members, generator)]    # [B, n]

        batch = min(cfg.batch_size, n_train)
        per_epoch = math.ceil(n_train / batch)
        steps = min(max_steps, epochs * per_epoch)
        optimiser = torch.optim.Adam(self.parameters(), lr=cfg.learning_rate, fused=True)
        nll_history = torch.empty(steps)
        mse_history = torch.empty(steps)
        order = resample
        for i in range(steps):
            j = i % per_epoch
            if j == 0:      # a new epoch: each member reshuffles its own resample
                shuffle = torch.argsort(torch.rand(self.members, n_train, generator=generator), 1)
                order = resample.gather(1, shuffle)
            idx = order[:, j * batch:(j + 1) * batch]                          # [B, b]
            mean, logvar = self(x[idx])
            error = (mean - y[idx]).square()
            nll = (error * torch.exp(-logvar) + logvar).mean((1, 2)).sum()
            bounds = cfg.logvar_bound_weight * (self.max_logvar.sum() - self.min_logvar.sum())
            loss = nll + bounds + self._decay()
            if not bool(torch.isfinite(loss)):
                self.load_state_dict(before)
                raise FitDiverged(f"ensemble fit step {i + 1} of {steps}: loss = "
                                  f"{float(loss.detach())!r} (NLL {float(nll.detach())!r}): "
                                  "not finite, the ensemble is left as it was before the fit")
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            nll_history[i] = nll.detach() / self.members
            mse_history[i] = error.detach().mean()

        bad = [name for name, value in self.state_dict().items()
               if value.is_floating_point() and not bool(torch.isfinite(value).all())]
        if bad:     # a finite loss can still overflow a gradient into Adam
            self.load_state_dict(before)
            raise FitDiverged(f"ensemble fit: weights {bad[:4]} not finite after {steps} "
                              "steps; the ensemble is left as it was before the fit")
        self.fit_count += 1
        holdout_mse = None
        if n_holdout:
            with torch.no_grad():
                mean, _ = self(x[holdout].expand(self.members, -1, -1))
                holdout_mse = (mean - y[holdout]).square().mean((1, 2)).tolist()
        tail = max(1, steps // 10)
        return {
            "steps": steps,
            "epochs": math.ceil(steps / per_epoch),
            "loss_first": float(nll_history[:tail].mean()),
            "loss_last": float(nll_history[-tail:].mean()),
            "mse_last": float(mse_history[-tail:].mean()),
            "holdout_mse": holdout_mse,
            "loss_history": nll_history.numpy(),
            "train_rows": n_train,
            "fit_time_s": time.perf_counter() - started,
        }


def _rows(name: str, value: Any, shape_tail: tuple[int, ...]) -> Tensor:
    """``value`` as float32 (N, *shape_tail), all finite (fit data enters the system here)."""
    tensor = torch.as_tensor(value.detach() if isinstance(value, Tensor) else np.asarray(value),
                             dtype=torch.float32)
    if tensor.dim() != 1 + len(shape_tail) or tuple(tensor.shape[1:]) != shape_tail:
        expected = "".join(f", {d}" for d in shape_tail)
        raise InvalidInput(f"{name} has shape {tuple(tensor.shape)}: expected (N{expected})")
    require_finite(name, tensor)
    return tensor


def decision_floor_flops(cfg: PETSConfig, pending_steps: int = 0) -> int:
    """Multiply-adds of the networks in one decision (twice this in FLOPs), the floor its
    time is compared with: every particle through the d pending actions, then
    ``iterations`` x ``population`` candidates and the returned mean, each with
    ``particles`` particles over ``horizon`` steps; each row passes one member's layers.
    An early stop (``stop_variance``) can only make a decision cheaper than this."""
    widths = [INPUT_DIM] + [cfg.hidden_units] * cfg.hidden_layers + [2 * STATE_DIM]
    per_row = sum(a * b for a, b in zip(widths[:-1], widths[1:]))
    rows = cfg.particles * (pending_steps + cfg.horizon * (cfg.iterations * cfg.population + 1))
    return per_row * rows


# --------------------------------------------------------------------------- TS-infinity

def particle_members(particles: int, members: int) -> Tensor:
    """[P] the member each particle is bound to (particle p: member p mod B), as laid out by
    ``propagate_particles``."""
    return torch.arange(particles) % members


def _sample_step(predict: Predict, state: Tensor, action: Tensor, noise: Tensor) -> Tensor:
    """One draw s' = s + mu_b + sigma_b eps for every row of every member block [B, M, 4]."""
    mean, std = predict(state, action)
    return torch.addcmul(state + mean, std, noise)


def _start_particles(predict: Predict, members: int, state: Tensor, pending: Tensor,
                     per_member: int, generator: torch.Generator) -> Tensor:
    """d-step: the particles [B, P/B, 4] at s_{k+d}, each propagated by its own member
    through the d pending actions (so the plan starts from the predicted spread of s_{k+d},
    not from one guess of it)."""
    particles = state.reshape(1, 1, STATE_DIM).expand(members, per_member, STATE_DIM)
    pending = pending.clamp(-1.0, 1.0)              # what the saturating motor plays
    noise = torch.randn((pending.shape[0], members, per_member, STATE_DIM),
                        generator=generator)
    for i in range(pending.shape[0]):
        particles = _sample_step(predict, particles, pending[i].expand(members, per_member),
                                 noise[i])
    return particles


def _rollout(predict: Predict, starts: Tensor, actions: Tensor,
             generator: torch.Generator) -> Tensor:
    """States s_1..s_H [H, B, P/B, N, 4] of N sequences ``actions`` [H, N] in [-1, 1], every
    particle of every sequence from its start in ``starts`` [B, P/B, 4] on its own member."""
    members, per_member = starts.shape[:2]
    horizon, n = actions.shape
    state = starts.unsqueeze(2).expand(members, per_member, n, STATE_DIM) \
        .reshape(members, per_member * n, STATE_DIM)
    # member b's block holds its particles' copies of all N sequences, particle-major
    block_actions = actions.unsqueeze(1).expand(horizon, per_member, n) \
        .reshape(horizon, 1, per_member * n).expand(horizon, members, per_member * n)
    noise = torch.randn((horizon, members, per_member * n, STATE_DIM), generator=generator)
    states = []
    for t in range(horizon):            # _sample_step, inlined: this is the inner loop
        mean, std = predict(state, block_actions[t])
        state = torch.addcmul(state + mean, std, noise[t])
        states.append(state)
    return torch.stack(states).view(horizon, members, per_member, n, STATE_DIM)


def propagate_particles(ensemble: Ensemble, state: Any, actions: Any, particles: int,
                        generator: torch.Generator, pending_actions: Any = ()) -> Tensor:
    """TS-infinity rollouts: [H, P, N, 4] states s_1..s_H of ``particles`` particles for each
    of the N sequences ``actions`` [H, N] (or one sequence [H]) from ``state`` [4], after
    the pending actions. Particle p samples from member ``particle_members(P, B)[p]`` at
    every step, the pending ones included (the layout of ``plan``'s rollouts)."""
    members = ensemble.members
    if particles % members:
        raise InvalidInput(f"particles = {particles}: must be a multiple of the ensemble's "
                           f"{members} members")
    state_t = torch.as_tensor(np.asarray(state, dtype=np.float32))
    acts = torch.as_tensor(np.asarray(actions, dtype=np.float32)).clamp(-1.0, 1.0)
    acts = acts.unsqueeze(1) if acts.dim() == 1 else acts
    pending = torch.as_tensor(np.asarray(pending_actions, dtype=np.float32)).reshape(-1)
    predict = ensemble.predictor()
    starts = _start_particles(predict, members, state_t, pending, particles // members,
                              generator)
    states = _rollout(predict, starts, acts, generator)        # [H, B, P/B, N, 4]
    # particle p = q B + b sits at block b, slot q
    return states.transpose(1, 2).reshape(acts.shape[0], particles, acts.shape[1], STATE_DIM)


def _returns(states: Tensor, actions: Tensor, task: TaskConfig) -> tuple[Tensor, Tensor]:
    """(expected return [N], finite [B]) of rollouts [H, B, P/B, N, 4] under [H, N].

    A particle is paid ``task.reward(s_{t+1}, a_t)`` for each transition up to the one that
    crosses the rotor limit, then nothing (the project's termination convention). A NaN / inf
    return is scored ``DIVERGED_RETURN`` so CEM can still rank; ``finite[b]`` says whether
    every state member b predicted was finite, which decides whether the plan may stand.
    """
    rewards = task_fn.reward(states, actions.unsqueeze(1).unsqueeze(1))     # [H, B, P/B, N]
    alive = task_fn.terminated(states, task).logical_not_().cumprod(0)
    if rewards.shape[0] > 1:
        rewards[1:].mul_(alive[:-1])
    returns = rewards.sum(0).mean((0, 1))
    finite = torch.isfinite(states).transpose(0, 1).reshape(states.shape[1], -1).all(1)
    return torch.nan_to_num_(returns, nan=DIVERGED_RETURN, posinf=DIVERGED_RETURN,
                             neginf=DIVERGED_RETURN), finite


# --------------------------------------------------------------------------- CEM

def _truncated_normal(shape: tuple[int, ...], generator: torch.Generator) -> Tensor:
    """Standard normal draws truncated to +-TRUNCATION (inverse CDF of a uniform on the
    truncated range: exact, and one generator call)."""
    lo = 0.5 * (1.0 + math.erf(-TRUNCATION / math.sqrt(2.0)))
    u = torch.rand(shape, generator=generator).mul_(1.0 - 2.0 * lo).add_(lo)
    return u.mul_(2.0).sub_(1.0).erfinv_().mul_(math.sqrt(2.0))


def _cem(predict: Predict, starts: Tensor, mean: Tensor, cfg: PETSConfig, task: TaskConfig,
         generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """PETS's CEM from the start particles: (final mean [H], last elites' mean return,
    finite [B] over every prediction made).

    Samples are mean + sqrt(v) z with z truncated at +-2 and the variance v capped so that
    mean +- 2 sqrt(v) stays within [-1, 1]: every sample is a valid action, without the pile
    of samples at the bounds that clipping a wide Gaussian would make.
    """
    horizon = mean.shape[0]
    var = torch.full_like(mean, cfg.init_std ** 2)
    finite = torch.ones(starts.shape[0], dtype=torch.bool)
    elites = cfg.elites
    elite_return = torch.tensor(DIVERGED_RETURN)
    for _ in range(cfg.iterations):
        room = torch.minimum(mean + 1.0, 1.0 - mean).div_(TRUNCATION).square_()
        std = torch.minimum(room, var).sqrt_()
        z = _truncated_normal((horizon, cfg.population), generator)
        actions = torch.addcmul(mean.unsqueeze(1), std.unsqueeze(1), z).clamp_(-1.0, 1.0)
        returns, ok = _returns(_rollout(predict, starts, actions, generator), actions, task)
        finite &= ok
        elite_returns, elite_idx = torch.topk(returns, elites)
        elite_actions = actions.index_select(1, elite_idx)                    # [H, K]
        mean = cfg.alpha * mean + (1.0 - cfg.alpha) * elite_actions.mean(1)
        var = cfg.alpha * var + (1.0 - cfg.alpha) * elite_actions.var(1, unbiased=False)
        elite_return = elite_returns.mean()
        if cfg.stop_variance > 0 and float(var.max()) < cfg.stop_variance:
            break
    return mean, elite_return, finite


def _require_finite_predictions(finite: Tensor, start: np.ndarray) -> None:
    """Refuse a plan made through a member that predicted NaN / inf anywhere (in the pending
    actions or in any rollout): its scores are meaningless and so is the plan."""
    if not bool(finite.all()):
        bad = torch.nonzero(~finite).reshape(-1).tolist()
        raise InvalidInput(f"plan refused: ensemble member(s) {bad} of {finite.shape[0]} "
                           "predicted non-finite states (NaN or inf): a diverging model; "
                           f"predicted start state {start.tolist()}")


def plan(state: Any, pending_actions: Any, ensemble: Ensemble, cfg: PETSConfig,
         task: TaskConfig, generator: torch.Generator, warm_start_mean: Any = None,
         shift: int | None = None) -> PlanResult:
    """One RT-PETS decision (call under ``torch.inference_mode``; ``PETSPlanner`` does).

    ``state`` [4] is s_k, ``pending_actions`` [d] the actions the buffer plays at ticks
    k..k+d-1. The particles go through those first, then CEM plans H^p actions for ticks
    k+d onwards. ``warm_start_mean`` (the previous plan's ``mean``) is advanced by ``shift``
    ticks, by default max(d, 1), when ``cfg.warm_start``. Returns the final CEM mean (PETS's
    solution) as ``actions`` and as ``mean``, its expected return over a fresh set of
    particles as ``predicted_return``, and the mean particle start as ``start_state``.
    NaN / inf inputs and non-finite predictions raise InvalidInput naming them.
    """
    state_t = torch.from_numpy(_checked("state", state, 4))
    pending_t = torch.from_numpy(_checked("pending_actions", pending_actions, None))
    members = ensemble.members
    if cfg.particles % members:
        raise InvalidInput(f"particles = {cfg.particles}: must be a multiple of the "
                           f"ensemble's {members} members")
    shift = max(pending_t.shape[0], 1) if shift is None else shift
    mean = shifted_mean(warm_start_mean if cfg.warm_start else None, shift, cfg.horizon) \
        .clamp_(-1.0, 1.0)

    predict = ensemble.predictor()
    starts = _start_particles(predict, members, state_t, pending_t, cfg.particles // members,
                              generator)
    mean, elite_return, finite = _cem(predict, starts, mean, cfg, task, generator)
    predicted, ok = _returns(_rollout(predict, starts, mean.unsqueeze(1), generator),
                             mean.unsqueeze(1), task)
    finite &= ok
    start = starts.mean((0, 1)).numpy().astype(np.float64)
    _require_finite_predictions(finite, start)
    actions = mean.numpy().astype(np.float64)
    if not np.isfinite(actions).all():
        raise InvalidInput(f"plan refused: actions {actions.tolist()} are not finite")
    return PlanResult(actions=actions, start_state=start, mean=actions.copy(),
                      predicted_return=float(predicted[0]),
                      elite_return=float(elite_return))


class PETSPlanner:
    """The stateful RT-PETS planner, shaped like ``HybridPlanner`` so a controller can drive
    either: keeps the warm-start mean and the sampling generator between decisions; the
    ensemble is swapped between decisions with ``set_networks`` (a refit never lands
    mid-plan). It plans eagerly (no torch.compile)."""

    #: the hybrid planner's compile diagnostics, for callers that report them
    compiled = False
    compile_error: str | None = None

    def __init__(self, ensemble: Ensemble, cfg: PETSConfig, task: TaskConfig,
                 seed: int) -> None:
        self.cfg = cfg
        self.task = task
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self.model = ensemble
        self._previous_mean: np.ndarray | None = None
        self._previous_start_tick: int | None = None

    def warmup(self, pending_steps: int) -> None:
        """One throw-away plan with d = ``pending_steps`` (torch's first calls are slow); the
        generator and the warm start are restored, so results do not depend on it."""
        generator_state = self.generator.get_state()
        self.plan(np.zeros(4), np.zeros(pending_steps))
        self.generator.set_state(generator_state)
        self.reset()

    def set_networks(self, model: Ensemble, agent: Any = None) -> None:
        """Plan with a new ensemble from the next decision on; ``agent`` is accepted for the
        controllers' common call and unused (PETS has no policy or value function)."""
        self.model = model

    def reset(self) -> None:
        """Forget the warm start (a new episode: the previous plan says nothing about it)."""
        self._previous_mean = None
        self._previous_start_tick = None

    def plan(self, state: Any, pending_actions: Any, start_tick: int | None = None,
             step: int | None = None, explore: bool = False) -> PlanResult:
        """Plan from s_k with the d actions pending; NaN/inf is refused before any work.

        ``start_tick`` (k + d) aligns the warm start with the previous plan's when
        consecutive plans start more than d ticks apart. Without it the shift is d.
        ``step`` and ``explore`` are the planners' common arguments and change nothing
        here: PETS explores through its CEM sampling alone, in every episode alike.
        """
        shift = warm_start_shift(start_tick, self._previous_start_tick)
        with torch_threads(self.cfg.threads), torch.inference_mode():
            result = plan(state, pending_actions, self.model, self.cfg, self.task,
                          self.generator, warm_start_mean=self._previous_mean, shift=shift)
        self._previous_mean = result.mean
        self._previous_start_tick = None if start_tick is None else int(start_tick)
        return result


class PETSLearner(LearnerCore):
    """RT-PETS learning: after every episode the ensemble is refitted on all of D_real
    (PETS's protocol); there is no policy or value function, and nothing is learned during
    an episode. The fit runs on a copy, which replaces ``model`` when it succeeds, so a
    controller planning with the old ensemble is never handed one that is half-fitted; a
    fit that diverges is refused (counted, logged) and the old ensemble stays."""

    FORMAT = "rthcp-pets-1"

    def __init__(self, config: RunConfig, capacity: int | None = None):
        super().__init__(config, capacity)
        self.model = ProbabilisticEnsemble(config.pets, config.seed)

    def between_episodes(self, step: int) -> bool:
        if len(self.real) < 2:
            return False
        t0 = time.perf_counter()
        data = self.real.arrays()
        fitted = copy.deepcopy(self.model)
        try:
            result = fitted.fit(data["state"], data["action"], data["next_state"],
                                generator=self.generator)
        except FitDiverged as err:
            self.stats.failed_model_fits += 1
            log.warning("ensemble refit on %d transitions refused (%d so far), the previous "
                        "ensemble is kept: %s", len(self.real), self.stats.failed_model_fits,
                        err)
            return False
        finally:
            self.stats.update_seconds += time.perf_counter() - t0
        self.model = fitted
        self.stats.model_fits += 1
        self.stats.last_model_loss = float(result["loss_last"])
        self.stats.version += 1
        log.info("ensemble refit %d on %d transitions: NLL %.4g -> %.4g (%.1f s)",
                 self.stats.model_fits, len(self.real), result["loss_first"],
                 result["loss_last"], time.perf_counter() - t0)
        return True

    def _network_states(self) -> dict:
        require_finite_tensors("model", self.model.state_dict())
        return {"model": self.model.state_dict()}

    def _load_network_states(self, payload: dict) -> None:
        require_network_entries(payload, ("model",))
        self.model.load_state_dict(payload["model"])
