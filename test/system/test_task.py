"""rthcp_core.system.task: the reward, termination, reset draw and policy features (docs/paper.md)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rthcp_core.config import TaskConfig
from rthcp_core.system import task

UPRIGHT = np.array([0.0, math.pi, 0.0, 0.0])


def _facts_reward(theta: float, alpha: float, theta_dot: float, alpha_dot: float,
                  a: float) -> float:
    """The paper's reward, written out term by term."""
    c = ((1 + math.cos(alpha)) ** 2 + math.sin(alpha) ** 2 + 0.5 * (math.cos(theta) - 1) ** 2
         + 5e-4 * theta_dot ** 2 + 2.5e-4 * alpha_dot ** 2 + 1e-5 * a ** 2)
    return math.exp(-0.5 * c)


def test_reward_is_one_exactly_upright_at_rest_with_zero_action():
    assert float(task.reward(UPRIGHT, 0.0)) == pytest.approx(1.0, abs=1e-15)
    assert float(task.reward(np.array([0.0, -math.pi, 0.0, 0.0]), 0.0)) == \
        pytest.approx(1.0, abs=1e-15)
    # anything else pays less: hanging, a moving pendulum, a turned rotor, a voltage
    for state, action in (([0, 0, 0, 0], 0.0), ([0, math.pi, 0, 1.0], 0.0),
                          ([0.5, math.pi, 0, 0], 0.0), ([0, math.pi, 0, 0], 1.0)):
        assert float(task.reward(np.array(state, dtype=float), action)) < 1.0


@pytest.mark.parametrize("state, action", [
    ((0.0, 0.0, 0.0, 0.0), 0.0),                # hanging at rest: exp(-2)
    ((0.3, 2.5, -4.0, 7.0), 0.5),
    ((-1.9, -3.0, 12.0, -17.0), -1.0),
    ((2 * math.pi, math.pi / 2, 0.0, 30.0), 1.0),
])
def test_reward_is_the_facts_formula(state, action):
    got = float(task.reward(np.array(state), action))
    assert got == pytest.approx(_facts_reward(*state, action), rel=1e-12)
    if state == (0.0, 0.0, 0.0, 0.0):
        assert got == pytest.approx(math.exp(-2.0), rel=1e-12)


def test_reward_lies_in_zero_one_and_numpy_and_torch_agree():
    rng = np.random.default_rng(0)
    states = rng.uniform(-1, 1, size=(500, 4)) * np.array([2.0, 4.0, 40.0, 60.0])
    actions = rng.uniform(-1, 1, size=500)
    r_np = task.reward(states, actions)
    assert r_np.shape == (500,) and np.all(r_np > 0) and np.all(r_np <= 1)
    r_torch = task.reward(torch.as_tensor(states), torch.as_tensor(actions))
    assert isinstance(r_torch, torch.Tensor)
    np.testing.assert_allclose(r_torch.numpy(), r_np, rtol=1e-12)
    r_f32 = task.reward(torch.as_tensor(states, dtype=torch.float32),
                        torch.as_tensor(actions, dtype=torch.float32))
    np.testing.assert_allclose(r_f32.numpy(), r_np, rtol=1e-5)


def test_terminated_at_the_rotor_limit():
    cfg = TaskConfig()
    limit = math.acos(cfg.rotor_limit_cos)              # about 1.983 rad (113.6 deg)
    assert math.degrees(limit) == pytest.approx(113.6, abs=0.05)
    for theta, done in ((0.0, False), (limit - 1e-6, False), (limit + 1e-6, True),
                        (-(limit + 1e-6), True), (-(limit - 1e-6), False), (math.pi, True)):
        state = np.array([theta, 0.3, 1.0, -1.0])
        assert bool(task.terminated(state, cfg)) is done, theta
    batch = torch.tensor([[0.0, 0, 0, 0], [limit + 0.01, 0, 0, 0]])
    assert task.terminated(batch, cfg).tolist() == [False, True]
    # the test reads cos(theta): an unwrapped full turn (theta = 2 pi) reads as the centre
    assert not bool(task.terminated(np.array([2 * math.pi, 0, 0, 0]), cfg))


def test_initial_state_within_reset_noise_and_seeded():
    cfg = TaskConfig(reset_noise=0.05)
    draws = np.array([task.initial_state(np.random.default_rng(seed), cfg)
                      for seed in range(200)])
    assert draws.shape == (200, 4)
    assert np.all(np.abs(draws) <= 0.05)
    assert np.abs(draws).max() > 0.04                      # it does use the range
    np.testing.assert_array_equal(task.initial_state(np.random.default_rng(7), cfg),
                                  task.initial_state(np.random.default_rng(7), cfg))
    assert not np.array_equal(draws[0], draws[1])
    np.testing.assert_array_equal(task.initial_state(np.random.default_rng(3),
                                                     TaskConfig(reset_noise=0.0)), np.zeros(4))


def test_features_shape_scaling_and_wrap_invariance():
    state = np.array([0.4, 2.9, -3.0, 8.0])
    f = task.features(state)
    assert f.shape == (task.FEATURE_DIM,)
    np.testing.assert_allclose(f, [math.cos(0.4), math.sin(0.4), math.cos(2.9), math.sin(2.9),
                                   -0.3, 0.4])
    rng = np.random.default_rng(1)
    batch = rng.uniform(-4, 4, size=(3, 5, 4))
    assert task.features(batch).shape == (3, 5, task.FEATURE_DIM)
    wrapped = batch.copy()
    wrapped[..., 0] += 2 * math.pi                           # theta + 2 pi
    wrapped[..., 1] -= 4 * math.pi                           # alpha - 4 pi
    np.testing.assert_allclose(task.features(wrapped), task.features(batch), atol=1e-12)
    torch_f = task.features(torch.as_tensor(batch))
    assert tuple(torch_f.shape) == (3, 5, task.FEATURE_DIM)
    np.testing.assert_allclose(torch_f.numpy(), task.features(batch), rtol=1e-12)


@pytest.mark.parametrize("as_torch", [False, True])
def test_reward_termination_and_features_along_another_component_axis(as_torch):
    """The planner keeps the components on axis 1 of [H, 4, n]: same values as rows."""
    rng = np.random.default_rng(1)
    rows = rng.uniform(-1, 1, size=(3, 7, 4)) * np.array([3.0, 4.0, 40.0, 60.0])
    actions = rng.uniform(-1, 1, size=(3, 7))
    layout = np.ascontiguousarray(rows.transpose(0, 2, 1))   # [H, 4, n]
    if as_torch:
        rows, layout, actions = (torch.as_tensor(x) for x in (rows, layout, actions))
    cfg = TaskConfig()
    np.testing.assert_array_equal(np.asarray(task.reward(layout, actions, dim=1)),
                                  np.asarray(task.reward(rows, actions)))
    np.testing.assert_array_equal(np.asarray(task.terminated(layout, cfg, dim=1)),
                                  np.asarray(task.terminated(rows, cfg)))
    feats = np.asarray(task.features(layout, dim=1))
    assert feats.shape == (3, task.FEATURE_DIM, 7)
    np.testing.assert_array_equal(feats.transpose(0, 2, 1), np.asarray(task.features(rows)))
