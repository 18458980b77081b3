"""The controllers the runner (and the ROS planner node) can drive: RT-HCP, TD3, RT-PETS
and RT-TDMPC.

Each turns (state s_k, the d actions pending for ticks k..k+d-1) into actions for ticks
k+d onwards. RT-HCP plans through the hybrid model, RT-PETS through its ensemble, RT-TDMPC
in its latent space; the TD3 baseline (d = 1) acts on s_k directly, as the paper's TD3
does on the robot.

``make_controller`` is the one place a run's controller is wired (seeds, exploration noise,
algorithm), for the headless trainer and the ROS planner node alike.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from rthcp_core.agent.planner import HybridPlanner
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.config import RunConfig
from rthcp_core.validation import require_finite

#: the exploration draws and the planner's sampling are seeded apart from the networks
#: (run seed) and from each other, so one can change without moving the other
EXPLORATION_SEED_OFFSET = 3
PLANNER_SEED_OFFSET = 4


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

    @property
    def agent(self) -> TD3Agent:
        return self.planner.agent

    def reset(self) -> None:
        self.planner.reset()

    def set_networks(self, model, agent: TD3Agent) -> None:
        """New weights from the next decision on (between decisions only)."""
        self.planner.set_networks(model, agent)

    def warmup(self, pending_steps: int) -> None:
        """A throw-away plan for this d (compiles it); leaves no trace in the results."""
        self.planner.warmup(pending_steps)

    def decide(self, state, pending, explore: bool,
               start_tick: int | None = None) -> np.ndarray:
        self.last_result = self.planner.plan(np.asarray(state, dtype=float),
                                             np.asarray(pending, dtype=float),
                                             start_tick=start_tick)
        actions = np.asarray(self.last_result.actions, dtype=float)
        return _explore(actions, self.noise_std(), self.rng) if explore else actions


class TD3Controller:
    """The model-free baseline: one action from pi(s_k), applied at tick k+1 (d = 1)."""

    planner: HybridPlanner | None = None      # no model, no planning

    def __init__(self, agent: TD3Agent, noise_std: Callable[[], float],
                 rng: np.random.Generator):
        self.agent = agent
        self.noise_std = noise_std
        self.rng = rng

    def reset(self) -> None:
        pass                          # pi(s) has no per-episode state

    def set_networks(self, model, agent: TD3Agent) -> None:
        self.agent = agent            # no model: pi(s) acts on s_k itself

    def warmup(self, pending_steps: int) -> None:
        """One throw-away pi(s) (torch's first call is slow); draws nothing from ``rng``."""
        self.agent.act(np.zeros(4), 0.0, self.rng)

    def decide(self, state, pending, explore: bool,
               start_tick: int | None = None) -> np.ndarray:
        state = np.asarray(state, dtype=float)
        require_finite("state", state)
        action = self.agent.act(state, self.noise_std() if explore else 0.0, self.rng)
        return np.array([action], dtype=float)


class PlanningController:
    """RT-PETS and RT-TDMPC: the plan as their planner returns it. Both explore through
    their own sampling (PETS's CEM; TD-MPC's seed phase, std schedule and action noise), so
    no noise is added here: the planner is told the training step and whether this is a
    training episode."""

    def __init__(self, planner, training_step: Callable[[], int], rng: np.random.Generator):
        self.planner = planner
        self.training_step = training_step
        self.rng = rng                 # reseeded by the runners like the others'; unused
        self.last_result = None

    def reset(self) -> None:
        self.planner.reset()

    def noise_std(self) -> float:
        """No noise on top of the plan (the planner samples its own)."""
        return 0.0

    def set_networks(self, model, agent) -> None:
        """New weights from the next decision on (between decisions only)."""
        self.planner.set_networks(model, agent)

    def warmup(self, pending_steps: int) -> None:
        self.planner.warmup(pending_steps)

    def decide(self, state, pending, explore: bool,
               start_tick: int | None = None) -> np.ndarray:
        self.last_result = self.planner.plan(
            np.asarray(state, dtype=float), np.asarray(pending, dtype=float),
            start_tick=start_tick, step=self.training_step() if explore else None,
            explore=explore)
        return np.asarray(self.last_result.actions, dtype=float)


def make_controller(config: RunConfig, model, agent,
                    training_step: Callable[[], int]
                    ) -> RTHCPController | TD3Controller | PlanningController:
    """The run's controller for ``config.algorithm``: RT-HCP, TD3, RT-PETS or RT-TDMPC.

    Exploration draws come from ``seed + EXPLORATION_SEED_OFFSET``, the planner's sampling
    from ``seed + PLANNER_SEED_OFFSET``. The noise std follows the agent's schedule at
    ``training_step()`` and is read from the controller's current agent, so new weights
    (``set_networks``) bring their own schedule with them.
    """
    rng = np.random.default_rng(config.seed + EXPLORATION_SEED_OFFSET)
    if config.algorithm == "rtpets":
        from rthcp_core.agent.pets import PETSPlanner
        return PlanningController(PETSPlanner(model, config.pets, config.task,
                                              seed=config.seed + PLANNER_SEED_OFFSET),
                                  training_step, rng)
    if config.algorithm == "rttdmpc":
        from rthcp_core.agent.tdmpc import TDMPCPlanner
        return PlanningController(TDMPCPlanner(agent, config.tdmpc,
                                               seed=config.seed + PLANNER_SEED_OFFSET),
                                  training_step, rng)
    if config.algorithm == "rthcp":
        planner = HybridPlanner(model, agent, config.planner, config.task,
                                seed=config.seed + PLANNER_SEED_OFFSET)
        return RTHCPController(
            planner, lambda: planner.agent.exploration_std(training_step()), rng)
    controller = TD3Controller(
        agent, lambda: controller.agent.exploration_std(training_step()), rng)
    return controller
