"""rthcp_core.agent.methods: the four methods behind one set of calls, headless end to end.

Each method's learner, untrained networks, controller and network snapshots come from the
same functions; RT-PETS and RT-TDMPC train, checkpoint, resume, evaluate and hand their
networks to the planner's loader like RT-HCP does (tiny networks, short runs)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from rthcp_core.agent.controllers import make_controller
from rthcp_core.agent.methods import fresh_networks, load_snapshot, make_learner, snapshot_networks
from rthcp_core.agent.pets import PETSLearner, ProbabilisticEnsemble
from rthcp_core.agent.schedule import Learner
from rthcp_core.agent.tdmpc import TDMPCAgent, TDMPCLearner
from rthcp_core.config import ConfigError, RunConfig, from_dict
from rthcp_core.graph.planner_logic import networks_from_payload
from rthcp_core.headless.trainer import evaluate, train
from rthcp_core.storage.checkpoint import latest_checkpoint, load_checkpoint

TINY = {"task": {"episode_steps": 100},
        "schedule": {"total_steps": 300, "eval_every": 150, "eval_episodes": 1,
                     "final_eval_episodes": 2, "checkpoint_every": 150,
                     "background_eval": False, "learning_starts": 64},
        "td3": {"hidden_sizes": [16, 16], "batch_size": 32},
        "planner": {"population": 32, "policy_samples": 4, "elites": 4, "torch_compile": False},
        "pets": {"hidden_units": 16, "particles": 5, "population": 32, "horizon": 5,
                 "iterations": 2, "max_fit_steps": 40},
        "tdmpc": {"mlp_hidden": 32, "encoder_hidden": 32, "latent_dim": 16, "samples": 32,
                  "elites": 8, "iterations": 2, "batch_size": 32, "seed_steps": 100}}


def tiny(algorithm: str, **overrides) -> RunConfig:
    return from_dict(RunConfig, {**TINY, "algorithm": algorithm, "delay_steps": 2 if
                                 algorithm != "td3" else 1, **overrides})


@pytest.mark.parametrize("algorithm, learner, model, agent", [
    ("rthcp", Learner, torch.nn.Module, object), ("td3", Learner, torch.nn.Module, object),
    ("rtpets", PETSLearner, ProbabilisticEnsemble, type(None)),
    ("rttdmpc", TDMPCLearner, type(None), TDMPCAgent)])
def test_each_method_builds_its_learner_networks_and_controller(algorithm, learner, model,
                                                                agent):
    config = tiny(algorithm)
    built = make_learner(config)
    assert type(built) is learner
    fresh_model, fresh_agent = fresh_networks(config)
    assert isinstance(fresh_model, model) and isinstance(fresh_agent, agent)
    controller = make_controller(config, fresh_model, fresh_agent, training_step=lambda: 500)
    actions = controller.decide(np.zeros(4), np.zeros(config.delay_steps), explore=False)
    assert actions.shape == (config.plan_horizon,) and np.all(np.abs(actions) <= 1.0)


@pytest.mark.parametrize("algorithm", ["rthcp", "rtpets", "rttdmpc"])
def test_a_snapshot_carries_the_networks_a_controller_plans_with(algorithm):
    config = tiny(algorithm)
    source = fresh_networks(dataclasses.replace(config, seed=1))
    target = fresh_networks(dataclasses.replace(config, seed=2))
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        if algorithm == "rtpets":      # an unfitted ensemble predicts no change, any seed
            source[0].biases[-1].add_(0.5)
        if algorithm == "rttdmpc":     # TD-MPC zero-initialises its reward and Q outputs
            for p in source[1].model.reward.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=generator))
    plans = []
    for model, agent in (source, target):
        controller = make_controller(config, model, agent, training_step=lambda: 500)
        plans.append(controller.decide(np.full(4, 0.1), np.zeros(2), explore=False))
    load_snapshot(*target, snapshot_networks(*source))
    controller = make_controller(config, *target, training_step=lambda: 500)
    again = controller.decide(np.full(4, 0.1), np.zeros(2), explore=False)
    np.testing.assert_allclose(again, plans[0], atol=1e-6)
    assert not np.allclose(plans[0], plans[1])


def test_every_algorithm_is_named_and_d_is_bounded_by_its_own_horizon():
    with pytest.raises(ConfigError, match="RunConfig.algorithm = 'pets': must be one of"):
        from_dict(RunConfig, {"algorithm": "pets"})
    with pytest.raises(ConfigError, match=r"must be <= pets.horizon \(5\)"):
        tiny("rtpets", delay_steps=6)
    with pytest.raises(ConfigError, match=r"must be <= tdmpc.horizon \(5\)"):
        tiny("rttdmpc", delay_steps=6)
    assert tiny("rtpets").plan_horizon == 5 and RunConfig(algorithm="rtpets").plan_horizon == 15
    assert RunConfig(algorithm="td3").plan_horizon == 1


@pytest.mark.parametrize("algorithm", ["rtpets", "rttdmpc"])
def test_a_baseline_trains_resumes_evaluates_and_loads_into_the_planner(algorithm, tmp_path):
    config = tiny(algorithm)
    summary = train(config, tmp_path, progress=False)
    assert summary["steps"] >= 300 and np.isfinite(summary["final_eval_return"])
    stats = summary["learner"]
    if algorithm == "rtpets":
        assert stats["model_fits"] >= 3 and stats["td3_updates"] == 0
    else:
        assert stats["tdmpc_updates"] >= 150 and stats["model_fits"] == 0
    checkpoint = latest_checkpoint(tmp_path / "checkpoints")
    payload = load_checkpoint(checkpoint)
    assert payload["format"] == {"rtpets": "rthcp-pets-1", "rttdmpc": "rthcp-tdmpc-1"}[algorithm]
    model, agent, meta = networks_from_payload(payload, expected=config)
    assert meta["step"] == summary["steps"]
    assert (model is None) == (algorithm == "rttdmpc") and (agent is None) == \
        (algorithm == "rtpets")
    with pytest.raises(ConfigError, match="algorithm"):
        networks_from_payload(payload, expected=tiny("rthcp"))
    longer = dataclasses.replace(config, schedule=dataclasses.replace(config.schedule,
                                                                      total_steps=450))
    assert train(longer, tmp_path, progress=False)["steps"] >= 450     # resumed, not anew
    report = evaluate(checkpoint, 2, tmp_path / "evaluation")
    assert report["episodes"] == 2 and np.isfinite(report["return"]["mean"])


def test_a_resumed_tdmpc_learner_samples_the_same_subsequences():
    config = tiny("rttdmpc")
    learner = make_learner(config)
    rng = np.random.default_rng(0)
    for episode in range(3):
        state = rng.normal(size=4)
        for k in range(40):
            nxt = state + 0.01 * rng.normal(size=4)
            learner.observe(state, float(rng.uniform(-1, 1)), 0.5, nxt, k == 39 and
                            episode == 1, episode)
            state = nxt
    restored = make_learner(config)
    restored.load_payload(learner.checkpoint_payload(120, 3))
    assert type(restored.real) is type(learner.real) and len(restored.real) == 120
    first = learner.real.sample(16, np.random.default_rng(5))
    second = restored.real.sample(16, np.random.default_rng(5))
    for key in first:
        torch.testing.assert_close(first[key], second[key], msg=key)


def test_calibration_refuses_a_d_past_the_methods_own_horizon():
    import logging

    from rthcp_core.graph.planner_worker import choose_delay

    def slow(controller, **kwargs):                 # T_i 0.5 s: d = 26 at 50 Hz
        return [0.5] * 20

    with pytest.raises(ConfigError, match=r"pets.horizon = 5: below the calibrated d = 26"):
        choose_delay(tiny("rtpets", delay_steps=0), None, 20, 1.0, logging.getLogger("t"),
                     slow, pause_s=0.0)
    with pytest.raises(ConfigError, match=r"tdmpc.horizon = 5: below the calibrated d"):
        choose_delay(tiny("rttdmpc", delay_steps=0), None, 20, 1.0, logging.getLogger("t"),
                     slow, pause_s=0.0)
