"""Controllers: what RT-HCP and TD3 hand the runner / planner node, and make_controller's wiring."""
import numpy as np
import pytest
import torch

from rthcp_core.agent.controllers import (EXPLORATION_SEED_OFFSET, PLANNER_SEED_OFFSET,
                                          RTHCPController, TD3Controller, make_controller)
from rthcp_core.agent.model import make_model
from rthcp_core.agent.planner import HybridPlanner
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.config import (FurutaParams, ModelConfig, PlannerConfig, RunConfig, TaskConfig,
                               TD3Config)
from rthcp_core.validation import InvalidInput

PLANNER = PlannerConfig(population=16, policy_samples=4, iterations=2, horizon=4, elites=4,
                        torch_compile=False)
NETS = TD3Config(hidden_sizes=[8, 8], exploration_noise_start=0.4,
                 exploration_noise_end=0.1, exploration_decay_steps=100)
TASK = TaskConfig()
STATE = np.array([0.1, 0.3, -0.5, 1.0])


def _planner(seed: int = 0) -> HybridPlanner:
    model = make_model(ModelConfig(), FurutaParams(), TASK, seed=0)
    return HybridPlanner(model, TD3Agent(NETS, 0), PLANNER, TASK, seed=seed)


def _rthcp(noise_std: float = 0.3, seed: int = 0) -> RTHCPController:
    return RTHCPController(_planner(seed), lambda: noise_std, np.random.default_rng(1))


def _td3(noise_std: float = 0.3) -> TD3Controller:
    return TD3Controller(TD3Agent(NETS, 0), lambda: noise_std, np.random.default_rng(1))


def _rng_state(controller) -> dict:
    return controller.rng.bit_generator.state


@pytest.mark.parametrize("d", [1, 2, 3])
def test_rthcp_returns_the_plans_horizon_of_actions_unperturbed_without_exploration(d):
    controller = _rthcp()
    before = _rng_state(controller)
    actions = controller.decide(STATE, [0.0] * d, explore=False, start_tick=d)
    assert actions.shape == (PLANNER.horizon,)
    np.testing.assert_array_equal(actions, controller.last_result.actions)
    assert _rng_state(controller) == before          # no exploration draw


def test_rthcp_explores_only_when_asked_and_clips_the_noise():
    controller = _rthcp(noise_std=0.3)
    explored = controller.decide(STATE, [0.0, 0.0], explore=True)
    planned = np.asarray(controller.last_result.actions)
    assert explored.shape == planned.shape and not np.allclose(explored, planned)
    assert np.all(np.abs(explored) <= 1.0)
    wild = _rthcp(noise_std=100.0).decide(STATE, [0.0, 0.0], explore=True)
    assert np.all(np.abs(wild) <= 1.0) and np.all(np.isin(wild, [-1.0, 1.0]))
    # a zero std explores nothing and draws nothing
    quiet = _rthcp(noise_std=0.0)
    before = _rng_state(quiet)
    np.testing.assert_array_equal(quiet.decide(STATE, [0.0, 0.0], explore=True),
                                  quiet.last_result.actions)
    assert _rng_state(quiet) == before


def test_td3_returns_one_action_and_explores_only_when_asked():
    controller = _td3(noise_std=0.3)
    greedy = controller.decide(STATE, [0.0], explore=False)
    assert greedy.shape == (1,)
    assert greedy[0] == pytest.approx(controller.agent.act(STATE, 0.0, None))
    before = _rng_state(controller)
    assert controller.decide(STATE, [0.0], explore=False)[0] == greedy[0]
    assert _rng_state(controller) == before
    explored = controller.decide(STATE, [0.0], explore=True)
    assert explored.shape == (1,) and explored[0] != greedy[0]
    assert _rng_state(controller) != before
    wild = _td3(noise_std=100.0).decide(STATE, [0.0], explore=True)
    assert abs(wild[0]) == 1.0


@pytest.mark.parametrize("make", [_rthcp, _td3], ids=["rthcp", "td3"])
def test_a_nan_state_is_refused_naming_it(make):
    bad = STATE.copy()
    bad[1] = np.nan
    with pytest.raises(InvalidInput, match="state"):
        make().decide(bad, [0.0], explore=True)


def test_reset_forgets_the_planners_warm_start():
    """After reset a decision is the one a fresh planner with the same sampling draws takes;
    without reset it starts from the previous plan's shifted mean."""
    def second_plan(reset: bool) -> np.ndarray:
        controller = _rthcp()
        controller.decide(STATE, [0.0, 0.0], explore=False, start_tick=2)
        generator = controller.planner.generator.get_state()
        if reset:
            controller.reset()
        return controller.decide(-STATE, [0.0, 0.0], explore=False, start_tick=4), generator

    after_reset, generator = second_plan(reset=True)
    fresh = _rthcp()
    fresh.planner.generator.set_state(generator)
    np.testing.assert_array_equal(
        after_reset, fresh.decide(-STATE, [0.0, 0.0], explore=False, start_tick=4))
    warm, _ = second_plan(reset=False)
    assert not np.array_equal(warm, after_reset)


def test_set_networks_and_warmup():
    controller = _td3()
    other = TD3Agent(NETS, 7)
    controller.set_networks(None, other)
    assert controller.agent is other
    before = _rng_state(controller)
    controller.warmup(1)
    assert _rng_state(controller) == before
    rthcp = _rthcp()
    model = make_model(ModelConfig(), FurutaParams(), TASK, seed=3)
    rthcp.set_networks(model, other)
    assert rthcp.planner.model is model and rthcp.agent is other is rthcp.planner.agent
    generator = rthcp.planner.generator.get_state()
    rthcp.warmup(2)
    assert torch.equal(rthcp.planner.generator.get_state(), generator)


def _run(algorithm: str, seed: int) -> RunConfig:
    return RunConfig(algorithm=algorithm, seed=seed, delay_steps=1, planner=PLANNER, td3=NETS)


@pytest.mark.parametrize("seed", [0, 5])
def test_make_controller_seeds_and_branches(seed):
    model = make_model(ModelConfig(), FurutaParams(), TASK, seed=0)
    agent = TD3Agent(NETS, 0)
    step = {"step": 0}
    rthcp = make_controller(_run("rthcp", seed), model, agent, lambda: step["step"])
    assert isinstance(rthcp, RTHCPController)
    planner = rthcp.planner
    assert planner.model is model and planner.agent is agent and planner.cfg == PLANNER
    assert planner.seed == seed + PLANNER_SEED_OFFSET
    assert torch.equal(planner.generator.get_state(),
                       torch.Generator().manual_seed(seed + PLANNER_SEED_OFFSET).get_state())
    expected_rng = np.random.default_rng(seed + EXPLORATION_SEED_OFFSET).bit_generator.state
    assert _rng_state(rthcp) == expected_rng
    td3 = make_controller(_run("td3", seed), model, agent, lambda: step["step"])
    assert isinstance(td3, TD3Controller) and td3.planner is None and td3.agent is agent
    assert _rng_state(td3) == expected_rng
    # the two seed offsets differ: exploration and planner sampling are separate streams
    assert EXPLORATION_SEED_OFFSET != PLANNER_SEED_OFFSET


@pytest.mark.parametrize("algorithm", ["rthcp", "td3"])
def test_make_controller_noise_follows_the_training_step_and_the_current_agent(algorithm):
    model = make_model(ModelConfig(), FurutaParams(), TASK, seed=0)
    step = {"step": 0}
    controller = make_controller(_run(algorithm, 0), model, TD3Agent(NETS, 0),
                                 lambda: step["step"])
    assert controller.noise_std() == pytest.approx(0.4)
    step["step"] = 50
    assert controller.noise_std() == pytest.approx(0.25)
    step["step"] = 10_000
    assert controller.noise_std() == pytest.approx(0.1)
    # new weights bring their own schedule (the planner node swaps agents in)
    slower = TD3Agent(TD3Config(hidden_sizes=[8, 8], exploration_noise_start=0.4,
                                exploration_noise_end=0.0, exploration_decay_steps=20_000), 1)
    controller.set_networks(model, slower)
    assert controller.noise_std() == pytest.approx(0.2)
