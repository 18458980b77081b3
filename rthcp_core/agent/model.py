"""Dynamics models the planner rolls forward: the analytic prior plus a learned residual
("hybrid", RT-HCP's physics-informed model) or a plain MLP ("mlp", the data-driven baseline).

Both share one interface, ``step(state[B, 4], action[B]) -> next_state[B, 4]`` (the planner
passes columns, [4, n] with ``dim=0``), and one structure:
``next = base(state, voltage) + net(inputs) * output_scale``, where ``base`` is the
prior (hybrid) or the identity (mlp). The network sees angle-wrapped, fixed-scale inputs
(``task.features`` plus the action) so it is periodic in the angles like the physics, and so a
model fitted on early data (pendulum hanging) is not fed inputs blown up by a data-fitted
input normaliser once the pendulum swings. Its output is scaled by ``output_scale``, the std
of its target fitted from data and kept as a buffer, so checkpoints carry it.

The fit follows APHYNITY (Yin et al., 2021): the residual should explain only what the prior
cannot, min ||F_a|| subject to the prediction fitting, optimised as
``L = ||F_a||^2 + lambda * L_pred`` with ``lambda += tau * L_pred`` after each step.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch
from torch import Tensor, nn

from rthcp_core.config import FurutaParams, ModelConfig, TaskConfig
from rthcp_core.system.physics import coefficients, prior_step
from rthcp_core.system.task import FEATURE_DIM, features
from rthcp_core.validation import InvalidInput, require_finite

STATE_DIM = 4
#: floor of a fitted output scale: a component the base already predicts exactly (the ideal
#: twin) must not turn float32 round-off into a large normalised loss.
MIN_OUTPUT_SCALE = 1e-5
_ANGLES = (0, 1)


class FitDiverged(InvalidInput):
    """A model fit whose loss or weights went non-finite; the weights were restored."""


def _mlp(inputs: int, hidden_units: int, hidden_layers: int, outputs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = inputs
    for _ in range(hidden_layers):
        layers += [nn.Linear(width, hidden_units), nn.SiLU()]
        width = hidden_units
    last = nn.Linear(width, outputs)
    # Zero output: an unfitted hybrid is exactly the prior, an unfitted mlp the identity.
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


class DynamicsModel(nn.Module):
    """next_state = base(state, voltage) + net(features(state), action) * output_scale."""

    #: a physics prior under the network: then the fit keeps the network's output small
    #: (APHYNITY's ||F_a||); a pure MLP's output is the whole dynamics and is not penalised.
    has_prior: bool = False

    def __init__(self, model_cfg: ModelConfig, params: FurutaParams, task: TaskConfig):
        super().__init__()
        self.params = params
        self.period_s = task.period_s
        self.max_voltage_v = task.max_voltage_v
        self.prior_substeps = model_cfg.prior_substeps
        self.net = _mlp(FEATURE_DIM + 1, model_cfg.hidden_units, model_cfg.hidden_layers,
                        STATE_DIM)
        self.register_buffer("output_scale", torch.ones(STATE_DIM))

    def base(self, state: Tensor, voltage_v: Tensor, dim: int = -1) -> Tensor:
        raise NotImplementedError

    def network_output(self, state: Tensor, action: Tensor, dim: int = -1) -> Tensor:
        """The network's normalised correction; ``action`` already clamped.

        ``dim=-1``: rows, state (..., 4) -> (..., 4). ``dim=0``: columns, state [4, n] ->
        [4, n], the same network evaluated as W x + b on column inputs (the planner's
        layout, see ``step``).
        """
        inputs = torch.cat((features(state, dim), action.unsqueeze(dim)), dim=dim)
        if dim == -1:
            return self.net(inputs)
        for layer in self.net:
            inputs = (torch.addmm(layer.bias.unsqueeze(1), layer.weight, inputs)
                      if isinstance(layer, nn.Linear) else layer(inputs))
        return inputs

    def step(self, state: Tensor, action: Tensor, dim: int = -1) -> Tensor:
        """Predict the state one control period ahead; float32 state (..., 4), action (...,).

        ``dim=0`` takes and returns states as columns [4, n] (action [n]): the planner's
        layout, in which each component is contiguous, so the compiled planner vectorises
        the prior and the features (rows interleave them: scalar loops, 3x slower).
        No input checks here: this is the planner's inner loop. Inputs are guarded where they
        enter the system (fit data, the ROS bridge, the twin).
        """
        if dim == -1 and action.dim() == state.dim():
            action = action[..., 0]
        action = action.clamp(-1.0, 1.0)    # the motor saturates; so does the twin
        scale = self.output_scale if dim == -1 else self.output_scale.unsqueeze(1)
        return (self.base(state, self.max_voltage_v * action, dim)
                + self.network_output(state, action, dim) * scale)

    forward = step


class HybridModel(DynamicsModel):
    """RT-HCP's model: the frictionless analytic prior plus a residual MLP."""

    has_prior = True

    def __init__(self, model_cfg: ModelConfig, params: FurutaParams, task: TaskConfig):
        super().__init__(model_cfg, params, task)
        # folded once (float32 0-dim tensors): the planner calls ``step`` 17 times a plan
        self.coefficients = coefficients(params, torch.zeros(()))

    def base(self, state: Tensor, voltage_v: Tensor, dim: int = -1) -> Tensor:
        return prior_step(state, voltage_v, self.coefficients, self.period_s,
                          self.prior_substeps, dim)


class MLPModel(DynamicsModel):
    """Data-driven baseline: an MLP predicts the state change, no physics."""

    def base(self, state: Tensor, voltage_v: Tensor, dim: int = -1) -> Tensor:
        return state


def make_model(model_cfg: ModelConfig, params: FurutaParams, task: TaskConfig,
               seed: int | None = None) -> DynamicsModel:
    """The model ``model_cfg.kind`` names; ``seed`` fixes the weight initialisation."""
    cls = {"hybrid": HybridModel, "mlp": MLPModel}.get(model_cfg.kind)
    if cls is None:
        raise InvalidInput(f"model kind = {model_cfg.kind!r}: must be 'hybrid' or 'mlp'")
    if seed is None:
        return cls(model_cfg, params, task)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cls(model_cfg, params, task)


# --------------------------------------------------------------------------- fitting

def _as_float_tensor(name: str, value, shape_tail: tuple[int, ...]) -> Tensor:
    tensor = torch.as_tensor(value.detach() if isinstance(value, Tensor) else np.asarray(value),
                             dtype=torch.float32)
    if tuple(tensor.shape[1:]) != shape_tail or tensor.dim() != 1 + len(shape_tail):
        expected = "".join(f", {d}" for d in shape_tail)
        raise InvalidInput(f"{name} has shape {tuple(tensor.shape)}: expected (N{expected})")
    require_finite(name, tensor)
    return tensor


def _continues(n: int, next_states: Tensor, states: Tensor, episode_id, episode_start) -> Tensor:
    """cont[i]: transition i + 1 follows transition i in the same episode (cont[N-1] False)."""
    cont = torch.zeros(n, dtype=torch.bool)
    if episode_id is not None:
        ids = np.asarray(episode_id).reshape(-1)
        if ids.shape != (n,):
            raise InvalidInput(f"episode_id has shape {np.shape(episode_id)}: expected ({n},)")
        cont[:-1] = torch.as_tensor(ids[1:] == ids[:-1])
    elif episode_start is not None:
        starts = np.asarray(episode_start, dtype=bool).reshape(-1)
        if starts.shape != (n,):
            raise InvalidInput(f"episode_start has shape {np.shape(episode_start)}: "
                               f"expected ({n},)")
        cont[:-1] = torch.as_tensor(~starts[1:])
    else:   # no episode information: contiguous where the data chains exactly
        cont[:-1] = (states[1:] == next_states[:-1]).all(dim=-1)
    return cont


def fit_normalisers(model: DynamicsModel, states: Tensor, actions: Tensor,
                    next_states: Tensor) -> None:
    """Set ``output_scale`` to the std of the network's target, next - base(state).

    The last layer is rescaled by old / new scale so a warm-started refit begins from the
    same predictions it ended with last time.
    """
    with torch.no_grad():
        voltage_v = model.max_voltage_v * actions.clamp(-1.0, 1.0)
        target = next_states - model.base(states, voltage_v)
        scale = target.std(dim=0).clamp_min(MIN_OUTPUT_SCALE)
        last = model.net[-1]
        ratio = model.output_scale / scale
        last.weight.mul_(ratio[:, None])
        last.bias.mul_(ratio)
        model.output_scale.copy_(scale)


def _base_jacobian(model: DynamicsModel, states: Tensor, voltage_v: Tensor) -> Tensor:
    """d base / d state at every recorded state, (N, 4, 4): one batched pass per output."""
    x = states.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        out = model.base(x, voltage_v)
        rows = [torch.autograd.grad(out[:, i].sum(), x, retain_graph=i < STATE_DIM - 1)[0]
                for i in range(STATE_DIM)]
    return torch.stack(rows, dim=1)


def fit_model(model: DynamicsModel, states, actions, next_states, cfg: ModelConfig, *,
              episode_id=None, episode_start=None,
              generator: torch.Generator | None = None) -> dict:
    """Fit ``model.net`` on transitions (s, a, s'), in place; returns the losses.

    Rows must be in time order. ``episode_id`` (or boolean ``episode_start``) keeps the
    ``cfg.rollout_steps``-step rollout windows from stitching across resets; without either,
    rows chain where ``next_states[i] == states[i + 1]`` exactly. A window that leaves its
    episode stops counting there, so short episodes still contribute their steps.
    Losses are in normalised units (errors divided by ``output_scale``). Runs
    min(cfg.max_fit_steps, cfg.fit_epochs passes) Adam steps of ``cfg.batch_size`` windows.

    Speed: from the second rollout step on, the prior is taken to first order about the
    recorded state, prior(s) ~ prior(s_data) + J(s_data) (s - s_data), with prior(s_data)
    and its Jacobian J computed once per fit. A few-step rollout stays close to the data,
    so this differs from the exact prior only to second order in that deviation, and it
    keeps the prior's RK4 (a few hundred small element-wise operations, forward and
    backward) out of the training loop: the fit then costs about what the pure MLP's does.
    The model that is saved and planned with always uses the exact prior.
    """
    states = _as_float_tensor("states", states, (STATE_DIM,))
    n = states.shape[0]
    actions = _as_float_tensor("actions", actions, ()) if np.ndim(actions) == 1 \
        else _as_float_tensor("actions", actions, (1,))[:, 0]
    next_states = _as_float_tensor("next_states", next_states, (STATE_DIM,))
    if n < 2 or actions.shape[0] != n or next_states.shape[0] != n:
        raise InvalidInput(f"fit data: need N >= 2 rows and the same N everywhere; got "
                           f"states {n}, actions {actions.shape[0]}, "
                           f"next_states {next_states.shape[0]}")
    cont = _continues(n, next_states, states, episode_id, episode_start)   # may refuse
    started = time.perf_counter()
    # a step on a non-finite loss (data the float32 fit overflows on, 1e20 rad/s) turns
    # every weight NaN: refused, with the model as it was before the fit
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    actions = actions.clamp(-1.0, 1.0)
    voltage_v = model.max_voltage_v * actions
    fit_normalisers(model, states, actions, next_states)
    scale = model.output_scale.clone()
    with torch.no_grad():
        base0 = model.base(states, voltage_v)          # first rollout step starts on data

    horizon = cfg.rollout_steps
    window = (torch.arange(n)[:, None] + torch.arange(horizon)).clamp_max(n - 1)   # (N, K)
    valid = torch.ones(n, horizon, dtype=torch.bool)
    if horizon > 1:
        valid[:, 1:] = torch.cumprod(cont[window[:, :-1]].to(torch.uint8), dim=1).bool()
    jacobian = _base_jacobian(model, states, voltage_v) if model.has_prior and horizon > 1 \
        else None

    steps = min(cfg.max_fit_steps, math.ceil(cfg.fit_epochs * n / cfg.batch_size))
    batch = min(cfg.batch_size, n)
    epochs = math.ceil(steps * batch / n)
    order = torch.cat([torch.randperm(n, generator=generator) for _ in range(epochs)])

    optimiser = torch.optim.Adam(model.net.parameters(), lr=cfg.learning_rate, fused=True)
    lam = torch.tensor(float(cfg.aphynity_lambda0))
    pred_history = torch.empty(steps)
    penalty_history = torch.empty(steps)
    zero = torch.zeros(())
    for i in range(steps):
        start = order[i * batch:(i + 1) * batch]
        rows, mask = window[start], valid[start]                        # (B, K)
        acts = actions[rows]                                            # (B, K)
        state = states[start]
        predicted, outputs = [], []
        for k in range(horizon):
            if k == 0:
                base = base0[start]
            elif jacobian is None:
                base = model.base(state, voltage_v[rows[:, k]])        # identity: cheap
            else:   # the prior to first order about the recorded state (see docstring)
                deviation = (state - states[rows[:, k]]).unsqueeze(-1)
                base = base0[rows[:, k]] + (jacobian[rows[:, k]] @ deviation).squeeze(-1)
            out = model.network_output(state, acts[:, k])
            state = base + out * scale
            predicted.append(state)
            outputs.append(out)
        error = ((torch.stack(predicted, 1) - next_states[rows]) / scale).square().mean(-1)
        count = mask.sum()
        # where, not multiply: a masked step that ran off its episode must not inject NaN.
        pred_loss = torch.where(mask, error, zero).sum() / count
        penalty = torch.where(mask, torch.stack(outputs, 1).square().mean(-1), zero).sum() / count
        loss = penalty + lam * pred_loss if model.has_prior else pred_loss
        if not bool(torch.isfinite(loss)):
            model.load_state_dict(before)
            raise FitDiverged(f"model fit step {i + 1} of {steps}: loss = {float(loss.detach())!r} "
                              f"(prediction {float(pred_loss.detach())!r}, output_scale "
                              f"{scale.tolist()}): not finite, the model is left as it was "
                              "before the fit")
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        lam = lam + cfg.aphynity_tau * pred_loss.detach()
        pred_history[i] = pred_loss.detach()
        penalty_history[i] = penalty.detach()

    bad = [name for name, value in model.state_dict().items()
           if value.is_floating_point() and not bool(torch.isfinite(value).all())]
    if bad:     # a finite loss can still overflow a gradient into Adam
        model.load_state_dict(before)
        raise FitDiverged(f"model fit: weights {bad[:4]} not finite after {steps} steps; "
                          "the model is left as it was before the fit")
    tail = max(1, steps // 10)
    return {
        "steps": steps,
        "windows": int(valid[:, -1].sum()),          # full-horizon windows in the data
        "pred_loss_first": float(pred_history[:tail].mean()),
        "pred_loss_last": float(pred_history[-tail:].mean()),
        "residual_norm_last": float(penalty_history[-tail:].mean()),
        "aphynity_lambda": float(lam) if model.has_prior else float("nan"),
        "output_scale": scale.tolist(),
        "pred_loss_history": pred_history.numpy(),
        "fit_time_s": time.perf_counter() - started,
    }


# --------------------------------------------------------------------------- evaluation

def predict_trajectory(model: DynamicsModel, start_state, actions) -> Tensor:
    """Open-loop rollout: states (T+1, 4) from ``start_state`` (4,) under ``actions`` (T,).

    Batched too: ``start_state`` (M, 4) and ``actions`` (M, T) give (M, T+1, 4).
    """
    state = torch.as_tensor(np.asarray(start_state), dtype=torch.float32)
    acts = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    if state.shape[-1] != STATE_DIM or acts.shape[:-1] != state.shape[:-1]:
        raise InvalidInput(f"start_state {tuple(state.shape)} and actions {tuple(acts.shape)}: "
                           "expected (4,) and (T,), or (M, 4) and (M, T)")
    require_finite("start_state", state)
    require_finite("actions", acts)
    out = [state]
    with torch.inference_mode():
        for k in range(acts.shape[-1]):
            state = model.step(state, acts[..., k])
            out.append(state)
    return torch.stack(out, dim=-2)


def multistep_error(model: DynamicsModel, true_states, actions,
                    components: tuple[int, ...] = _ANGLES) -> np.ndarray:
    """RMS open-loop prediction error k = 1..T steps ahead (the paper's Fig. 7 evaluation).

    ``true_states`` (T+1, 4) or (M, T+1, 4), ``actions`` (T,) or (M, T); the rollout starts
    from ``true_states[..., 0, :]``. RMS is over ``components`` (default the two angles,
    in rad) and the M trajectories. Angle errors are wrapped to (-pi, pi]: a prediction a
    full turn off lands the pendulum where the truth is, which is what the task scores.
    """
    truth = torch.as_tensor(np.asarray(true_states), dtype=torch.float32)
    acts = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    if truth.dim() not in (2, 3) or truth.shape[-2] != acts.shape[-1] + 1:
        raise InvalidInput(f"true_states {tuple(truth.shape)} and actions {tuple(acts.shape)}:"
                           " expected (T+1, 4) and (T,), or (M, T+1, 4) and (M, T)")
    require_finite("true_states", truth)
    predicted = predict_trajectory(model, truth[..., 0, :], acts)
    error = predicted - truth
    for c in _ANGLES:
        error[..., c] = torch.atan2(torch.sin(error[..., c]), torch.cos(error[..., c]))
    error = error[..., 1:, list(components)]                  # drop the (exact) start
    if error.dim() == 3:                                      # (M, T, C) -> (T, M*C)
        error = error.transpose(0, 1).reshape(error.shape[1], -1)
    return error.square().mean(dim=-1).sqrt().numpy()


def episode_windows(states, actions, next_states, episode_id, horizon: int, every: int):
    """Held-out (true_states [M, T+1, 4], actions [M, T]) windows for ``multistep_error``.

    A window starts every ``every`` rows and never crosses an episode boundary, so each one
    is a real trajectory of ``horizon`` steps from a recorded start state (the paper's Fig. 7).
    """
    states, actions, next_states = (np.asarray(x) for x in (states, actions, next_states))
    episode_id = np.asarray(episode_id)
    starts = [i for i in range(0, len(states) - horizon + 1, every)
              if (episode_id[i:i + horizon] == episode_id[i]).all()]
    if not starts:
        raise InvalidInput(f"no {horizon}-step window inside one episode in {len(states)} rows")
    truth = np.stack([np.concatenate([states[i:i + 1], next_states[i:i + horizon]])
                      for i in starts])
    return truth, np.stack([actions[i:i + horizon] for i in starts])
