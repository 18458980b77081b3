"""The swing-up task: reward, termination, reset distribution and policy features.

One definition used by the twin, the planner (batched torch), the learner and the ROS
nodes, so what the planner optimises is exactly what the environment pays.
Actions are normalised, a in [-1, 1]; the motor voltage is ``max_voltage_v * a``.
"""
from __future__ import annotations

import numpy as np
import torch

from rthcp_core.config import TaskConfig
from rthcp_core.system.physics import _ops

#: features fed to the actor and critics: (cos t, sin t, cos a, sin a, t_dot/10, a_dot/20)
FEATURE_DIM = 6
_RATE_SCALES = (10.0, 20.0)


def _components(state, dim: int):
    """(theta, alpha, theta_dot, alpha_dot) of states whose components lie along ``dim``:
    the last axis everywhere except in the planner, which keeps them on an earlier one."""
    if dim == -1:
        return tuple(state[..., i] for i in range(4))
    if isinstance(state, torch.Tensor):
        return state.unbind(dim)
    return tuple(np.moveaxis(np.asarray(state), dim, 0))


def reward(state, action, dim: int = -1):
    """r = exp(-0.5 c) in (0, 1] (docs/paper.md); ``state`` (..., 4), ``action`` (...,).

    Everywhere in rthcp a transition (s_t, a_t, s_{t+1}) pays ``reward(s_{t+1}, a_t)``: the
    state the action led to, which is what the robot can measure after the tick. ``dim``
    is the state's component axis (``action`` has the state's shape without it).
    """
    xp = _ops(state)
    theta, alpha, theta_dot, alpha_dot = _components(state, dim)
    cost = ((1 + xp.cos(alpha)) ** 2 + xp.sin(alpha) ** 2 + 0.5 * (xp.cos(theta) - 1) ** 2
            + 5e-4 * theta_dot ** 2 + 2.5e-4 * alpha_dot ** 2 + 1e-5 * action ** 2)
    return xp.exp(-0.5 * cost)


def terminated(state, task: TaskConfig, dim: int = -1):
    """Mechanical safety: the rotor has turned past the limit (cos theta < rotor_limit_cos)."""
    xp = _ops(state)
    return xp.cos(_components(state, dim)[0]) < task.rotor_limit_cos


def episode_seed(run_seed: int, episode: int) -> int:
    """The seed of a run's episode ``episode`` (its reset draw), the same in every runner."""
    return run_seed * 100_003 + episode


def initial_state(rng: np.random.Generator, task: TaskConfig) -> np.ndarray:
    """Hanging at rest, each component uniform in +-reset_noise."""
    return rng.uniform(-task.reset_noise, task.reset_noise, size=4)


def features(state, dim: int = -1):
    """Angle-wrapped, scaled policy input: angles enter as cos/sin, rates scaled to ~[-1, 1].

    The features lie along ``dim``, the state's component axis."""
    xp = _ops(state)
    theta, alpha, theta_dot, alpha_dot = _components(state, dim)
    parts = (xp.cos(theta), xp.sin(theta), xp.cos(alpha), xp.sin(alpha),
             theta_dot / _RATE_SCALES[0], alpha_dot / _RATE_SCALES[1])
    if xp is torch:
        return torch.stack(parts, dim=dim)
    return np.stack(parts, axis=dim)
