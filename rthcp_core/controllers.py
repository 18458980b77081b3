"""The two controllers the runner (and the ROS planner node) can drive: RT-HCP and TD3.

Both turn (state s_k, the d actions pending for ticks k..k+d-1) into actions for ticks
k+d onwards. RT-HCP plans through the hybrid model; the TD3 baseline (d = 1) acts on s_k
directly, as the paper's TD3 does on the robot.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from rthcp_core.planner import HybridPlanner
from rthcp_core.td3 import TD3Agent
from rthcp_core.validation import require_finite


def _explore(actions: np.ndarray, noise_std: float, rng: np.random.Generator) -> np.ndarray:
    if noise_std <= 0:
        return actions
    return np.clip(actions + rng.normal(0.0, noise_std, size=actions.shape), -1.0, 1.0)


class RTHCPController:
    """Hybrid CEM d-step MPC; in training episodes the executed plan gets exploration noise."""

    def __init__(self, planner: HybridPlanner, noise_std: Callable[[], float],
                 rng: np.random.Generator):
        self.planner = planner
        self.noise_std = noise_std
        self.rng = rng
        self.last_result = None

    def reset(self) -> None:
        self.planner.reset()

    def decide(self, state, pending, explore: bool,
               start_tick: int | None = None) -> np.ndarray:
        self.last_result = self.planner.plan(np.asarray(state, dtype=float),
                                             np.asarray(pending, dtype=float),
                                             start_tick=start_tick)
        actions = np.asarray(self.last_result.actions, dtype=float)
        return _explore(actions, self.noise_std(), self.rng) if explore else actions


class TD3Controller:
    """The model-free baseline: one action from pi(s_k), applied at tick k+1 (d = 1)."""

    def __init__(self, agent: TD3Agent, noise_std: Callable[[], float],
                 rng: np.random.Generator):
        self.agent = agent
        self.noise_std = noise_std
        self.rng = rng

    def reset(self) -> None:
        pass                          # pi(s) has no per-episode state

    def decide(self, state, pending, explore: bool,
               start_tick: int | None = None) -> np.ndarray:
        state = np.asarray(state, dtype=float)
        require_finite("state", state)
        action = self.agent.act(state, self.noise_std() if explore else 0.0, self.rng)
        return np.array([action], dtype=float)
