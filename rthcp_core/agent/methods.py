"""The four methods behind one set of calls: RT-HCP, TD3, RT-PETS and RT-TDMPC.

``RunConfig.algorithm`` is read here, and in ``controllers.make_controller``, and nowhere
else: the trainer, the evaluation worker, the ROS learner and the ROS planner build a
method's learner, its networks and their snapshots through these functions, so all four run
in the same runner, twin, evaluation and live graph.

Networks are a (model, agent) pair, as the controllers take them: RT-HCP plans with both
(the hybrid model, TD3's actor and critics), TD3 with the agent, RT-PETS with its ensemble
(agent None), RT-TDMPC with its agent (TOLD holds model and policy; model None).
"""
from __future__ import annotations

import io
from typing import Any

import torch

from rthcp_core.agent.schedule import Learner, LearnerCore
from rthcp_core.config import RunConfig

#: the agent's networks an RT-HCP or TD3 evaluation plans with (targets, optimisers stay)
_EVALUATED_TD3_NETS = ("actor", "critic1", "critic2")


def make_learner(config: RunConfig, capacity: int | None = None) -> LearnerCore:
    """The learner of ``config.algorithm``, with untrained networks."""
    if config.algorithm == "rtpets":
        from rthcp_core.agent.pets import PETSLearner
        return PETSLearner(config, capacity)
    if config.algorithm == "rttdmpc":
        from rthcp_core.agent.tdmpc import TDMPCLearner
        return TDMPCLearner(config, capacity)
    return Learner(config, capacity)


def fresh_networks(config: RunConfig, seed_model: bool = True) -> tuple[Any, Any]:
    """Untrained (model, agent) of ``config.algorithm``, seeded from ``config.seed``
    (RT-HCP's model from torch's global stream instead with ``seed_model`` False, as the
    learner draws it)."""
    if config.algorithm == "rtpets":
        from rthcp_core.agent.pets import ProbabilisticEnsemble
        return ProbabilisticEnsemble(config.pets, config.seed), None
    if config.algorithm == "rttdmpc":
        from rthcp_core.agent.tdmpc import TDMPCAgent
        return None, TDMPCAgent(config.tdmpc, config.seed)
    from rthcp_core.agent.model import make_model
    from rthcp_core.agent.td3 import TD3Agent
    return (make_model(config.model, config.physics, config.task,
                       seed=config.seed if seed_model else None),
            TD3Agent(config.td3, config.seed))


def _agent_state(agent: Any) -> dict | None:
    if agent is None:
        return None
    from rthcp_core.agent.td3 import TD3Agent
    if isinstance(agent, TD3Agent):
        return {name: getattr(agent, name).state_dict() for name in _EVALUATED_TD3_NETS}
    return agent.state_dict()


def snapshot_networks(model: Any, agent: Any) -> bytes:
    """What a controller plans with, serialised (a copy: training goes on)."""
    buffer = io.BytesIO()
    torch.save({"model": None if model is None else model.state_dict(),
                "agent": _agent_state(agent)}, buffer)
    return buffer.getvalue()


def load_snapshot(model: Any, agent: Any, snapshot: bytes) -> None:
    """Load a ``snapshot_networks`` into networks of the same method and sizes."""
    state = torch.load(io.BytesIO(snapshot), weights_only=True)
    if model is not None:
        model.load_state_dict(state["model"])
    if agent is None:
        return
    from rthcp_core.agent.td3 import TD3Agent
    if isinstance(agent, TD3Agent):
        for name in _EVALUATED_TD3_NETS:
            getattr(agent, name).load_state_dict(state["agent"][name])
    else:
        agent.load_state_dict(state["agent"])
