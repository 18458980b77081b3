"""The swing-up task: reward, termination, reset distribution and policy features.

One definition used by the twin, the planner (batched torch), the learner and the ROS
nodes, so what the planner optimises is exactly what the environment pays.
Actions are normalised, a in [-1, 1]; the motor voltage is ``max_voltage_v * a``.
"""
from __future__ import annotations

import numpy as np
import torch

from rthcp_core.config import TaskConfig
from rthcp_core.physics import _ops

#: features fed to the actor and critics: (cos t, sin t, cos a, sin a, t_dot/10, a_dot/20)
FEATURE_DIM = 6
_RATE_SCALES = (10.0, 20.0)


def reward(state, action):
    """r = exp(-0.5 c) in (0, 1] (facts.md); ``state`` (..., 4), ``action`` (...,).

    Everywhere in rthcp a transition (s_t, a_t, s_{t+1}) pays ``reward(s_{t+1}, a_t)``: the
    state the action led to, which is what the robot can measure after the tick.
    """
    xp = _ops(state)
    theta, alpha, theta_dot, alpha_dot = (state[..., i] for i in range(4))
    cost = ((1 + xp.cos(alpha)) ** 2 + xp.sin(alpha) ** 2 + 0.5 * (xp.cos(theta) - 1) ** 2
            + 5e-4 * theta_dot ** 2 + 2.5e-4 * alpha_dot ** 2 + 1e-5 * action ** 2)
    return xp.exp(-0.5 * cost)


def terminated(state, task: TaskConfig):
    """Mechanical safety: the rotor has turned past the limit (cos theta < rotor_limit_cos)."""
    xp = _ops(state)
    return xp.cos(state[..., 0]) < task.rotor_limit_cos


def episode_seed(run_seed: int, episode: int) -> int:
    """The seed of a run's episode ``episode`` (its reset draw), the same in every runner."""
    return run_seed * 100_003 + episode


def initial_state(rng: np.random.Generator, task: TaskConfig) -> np.ndarray:
    """Hanging at rest, each component uniform in +-reset_noise."""
    return rng.uniform(-task.reset_noise, task.reset_noise, size=4)


def features(state):
    """Angle-wrapped, scaled policy input: angles enter as cos/sin, rates scaled to ~[-1, 1]."""
    xp = _ops(state)
    theta, alpha = state[..., 0], state[..., 1]
    parts = (xp.cos(theta), xp.sin(theta), xp.cos(alpha), xp.sin(alpha),
             state[..., 2] / _RATE_SCALES[0], state[..., 3] / _RATE_SCALES[1])
    if xp is torch:
        return torch.stack(parts, dim=-1)
    return np.stack(parts, axis=-1)
