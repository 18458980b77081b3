"""The twin: ideal == the prior, each unmodeled effect is live, and Gymnasium semantics."""
import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from rthcp_core.config import FurutaParams, RunConfig, TaskConfig, TwinConfig
from rthcp_core.system import physics
from rthcp_core.system.twin import FurutaTwinEnv, make_env
from rthcp_core.validation import InvalidInput

IDEAL = TwinConfig.ideal()
DEFAULT = TwinConfig()
SWING = np.array([0.2, 1.2, 2.0, -3.0])   # a start state where every term has work to do
DYNAMIC_EFFECTS = ["rotor_viscous_nms", "pendulum_viscous_nms", "rotor_coulomb_nm",
                   "pendulum_coulomb_nm", "cable_stiffness_nm_per_rad", "cable_damping_nms",
                   "actuator_lag_s", "param_errors"]
SENSING_EFFECTS = ["encoder_counts", "velocity_cutoff_rad_s", "angle_noise_counts"]


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 1)).astype(np.float32)


def _rollout(twin: TwinConfig, actions: np.ndarray, start=SWING, params=None, task=None):
    """(observations, true states) of an open-loop run; termination is ignored on purpose."""
    env = FurutaTwinEnv(task=task, params=params, twin=twin)
    obs, info = env.reset(seed=0, options={"state": start})
    observed, true = [obs], [info["true_state"]]
    for a in actions:
        obs, _, _, _, info = env.step(a)
        observed.append(obs)
        true.append(info["true_state"])
    return np.array(observed), np.array(true)


# --------------------------------------------------------------------- ideal twin == prior

def test_ideal_twin_reproduces_the_prior():
    """Same equations, same order of operations, float64 both: agreement to rounding.

    The twin runs Python floats and the prior torch float64; sin/cos may differ in the last
    ulp, and 100 steps of a swinging pendulum amplify that far less than to 1e-9.
    """
    task, params, actions = TaskConfig(), FurutaParams(), _actions(100, seed=1)
    observed, true = _rollout(IDEAL, actions)
    state = torch.tensor(SWING, dtype=torch.float64)
    for k, a in enumerate(actions):
        voltage = torch.tensor(task.max_voltage_v * float(a[0]), dtype=torch.float64)
        state = physics.prior_step(state, voltage, params, task.period_s, substeps=10)
        np.testing.assert_allclose(true[k + 1], state.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(observed, true)   # the ideal twin observes the exact state
    assert np.abs(true[-1] - SWING).max() > 0.5     # and it did move


def _energy_drift(substeps: int, start: np.ndarray, seconds: float = 5.0) -> float:
    params = FurutaParams(back_emf_v_s_per_rad=0.0)   # zero volts = zero torque
    twin = dataclasses.replace(IDEAL, substeps=substeps)
    zeros = np.zeros((round(seconds / TaskConfig().period_s), 1), np.float32)
    _, true = _rollout(twin, zeros, start, params)
    assert np.abs(true[:, 0]).max() > 0.1            # the rotor took part in the motion
    energy = physics.mechanical_energy(true, params)
    return float(np.abs(energy / energy[0] - 1.0).max())


def test_frictionless_twin_conserves_energy():
    """A large frictionless swing with zero torque keeps its energy at the default 500 Hz.

    The twin integrates with RK4, so the drift is O(h^4): well under 1% over 5 s at the
    default 10 substeps, and it shrinks with the substep as a fourth-order method's should.
    """
    start = np.array([0.0, 2.5, 0.0, 0.0])
    assert _energy_drift(TwinConfig().substeps, start) < 0.01
    coarse, fine = _energy_drift(5, start, 1.0), _energy_drift(10, start, 1.0)
    assert coarse / fine > 8.0      # fourth order: ~16x for half the step


# --------------------------------------------------------------------- each effect is live

@pytest.mark.parametrize("name", DYNAMIC_EFFECTS + SENSING_EFFECTS)
def test_each_effect_switches_on_and_off(name):
    """On alone vs ideal, and off alone vs default: both change what the agent sees.

    The robot's velocity filter is seen only where the task takes its rates from it."""
    actions = _actions(50, seed=2)
    dynamic = name in DYNAMIC_EFFECTS
    pick = 1 if dynamic else 0   # dynamics show in the true state, sensing in the observation
    task = TaskConfig(velocity_estimate="filter") if name == "velocity_cutoff_rad_s" else None
    only_on = dataclasses.replace(IDEAL, **{name: getattr(DEFAULT, name)})
    only_off = dataclasses.replace(DEFAULT, **{name: getattr(IDEAL, name)})
    for base, changed in ((IDEAL, only_on), (DEFAULT, only_off)):
        a = _rollout(base, actions, task=task)[pick]
        b = _rollout(changed, actions, task=task)[pick]
        assert np.abs(a - b).max() > 1e-4, f"{name} made no difference against {base}"
    if dynamic:   # the sensing stays exact when only a dynamic term is on
        observed, true = _rollout(only_on, actions)
        np.testing.assert_array_equal(observed, true)


@pytest.mark.parametrize("name", ["rotor_viscous_nms", "pendulum_viscous_nms",
                                  "rotor_coulomb_nm", "pendulum_coulomb_nm",
                                  "cable_damping_nms"])
def test_friction_terms_dissipate_energy(name):
    params = FurutaParams(back_emf_v_s_per_rad=0.0)
    zeros = np.zeros((100, 1), np.float32)
    _, ideal = _rollout(IDEAL, zeros, SWING, params)
    _, lossy = _rollout(dataclasses.replace(IDEAL, **{name: getattr(DEFAULT, name)}),
                        zeros, SWING, params)
    e_ideal = physics.mechanical_energy(ideal[-1], params)
    e_lossy = physics.mechanical_energy(lossy[-1], params)
    assert e_lossy < 0.995 * e_ideal


def test_cable_spring_pulls_the_rotor_to_centre():
    spring = dataclasses.replace(
        IDEAL, cable_stiffness_nm_per_rad=DEFAULT.cable_stiffness_nm_per_rad)
    params = FurutaParams(back_emf_v_s_per_rad=0.0)
    for theta in (0.5, -0.5):
        start = np.array([theta, 0.0, 0.0, 0.0])
        _, true = _rollout(spring, np.zeros((1, 1), np.float32), start, params)
        assert np.sign(true[1, 2]) == -np.sign(theta)
        _, rest = _rollout(IDEAL, np.zeros((1, 1), np.float32), start, params)
        np.testing.assert_array_equal(rest[1], start)    # without the cable it stays put


def test_actuator_lag_delays_the_voltage():
    lagged = dataclasses.replace(IDEAL, actuator_lag_s=0.005)
    env, ideal = FurutaTwinEnv(twin=lagged), FurutaTwinEnv(twin=IDEAL)
    rest = {"state": np.zeros(4)}
    env.reset(seed=0, options=rest)
    ideal.reset(seed=0, options=rest)
    full = np.ones(1, np.float32)
    assert ideal.step(full)[4]["applied_voltage_v"] == 4.0
    first = env.step(full)[4]["applied_voltage_v"]
    keep = math.exp(-0.002 / 0.005)
    expected = 4.0 * np.mean([1.0 - keep ** k for k in range(1, 11)])
    assert first == pytest.approx(expected, rel=1e-12)
    assert env.applied_voltage_v == first
    for _ in range(5):
        last = env.step(full)[4]["applied_voltage_v"]
    assert last == pytest.approx(4.0, abs=1e-6)


def test_encoder_quantises_and_noise_perturbs_the_angles():
    actions = _actions(20, seed=3)
    rad_per_count = 2.0 * math.pi / 2048
    coarse = dataclasses.replace(IDEAL, encoder_counts=2048)
    observed, true = _rollout(coarse, actions)
    counts = observed[1:, :2] / rad_per_count
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-9)
    assert np.abs(observed[1:, :2] - true[1:, :2]).max() <= 0.5 * rad_per_count + 1e-12

    noisy = dataclasses.replace(IDEAL, angle_noise_counts=3.0)
    observed, true = _rollout(noisy, actions)
    error_counts = (observed[1:, :2] - true[1:, :2]) / rad_per_count
    assert 1.5 < error_counts.std() < 6.0


def test_default_twin_makes_the_prior_wrong():
    """One-step prior predictions from what the robot measures: near-exact on the ideal twin,
    clearly off on the default twin, in the measured and in the true state alike."""
    task, params, actions = TaskConfig(), FurutaParams(), _actions(60, seed=4)
    start = np.array([0.0, 0.5, 0.0, 0.0])
    errors = {}
    for label, twin in (("ideal", IDEAL), ("default", DEFAULT)):
        observed, true = _rollout(twin, actions, start)
        voltage = torch.from_numpy(task.max_voltage_v * actions[:, 0].astype(np.float64))
        for kind, states in (("obs", observed), ("true", true)):
            pred = physics.prior_step(torch.from_numpy(states[:-1]), voltage, params,
                                      task.period_s, substeps=10).numpy()
            errors[label, kind] = np.abs(pred - states[1:]).mean()
    assert errors["ideal", "obs"] < 1e-9 and errors["ideal", "true"] < 1e-9
    assert errors["default", "obs"] > 1e-3
    assert errors["default", "true"] > 1e-3


# --------------------------------------------------------------------- gymnasium semantics

def test_gymnasium_env_checker_passes():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(FurutaTwinEnv(), skip_render_check=True)


def test_spaces_and_info():
    env = FurutaTwinEnv()
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float64 and env.observation_space.contains(obs)
    assert env.action_space.dtype == np.float32 and env.action_space.shape == (1,)
    obs, reward, terminated, truncated, info = env.step(np.array([0.5], np.float32))
    assert set(info) >= {"true_state", "applied_voltage_v", "tick"}
    assert info["tick"] == env.tick == 1
    assert 0.0 < reward <= 1.0
    np.testing.assert_array_equal(info["true_state"], env.true_state)
    env.true_state[0] = 99.0   # a copy: the caller cannot move the pendulum
    assert env.true_state[0] != 99.0


@pytest.mark.parametrize("bad", [np.array([np.nan], np.float32), [np.inf], float("-inf")])
def test_non_finite_action_is_refused_by_name(bad):
    env = FurutaTwinEnv()
    env.reset(seed=0)
    with pytest.raises(InvalidInput, match="action"):
        env.step(bad)
    assert env.tick == 0


def test_bad_action_shape_and_start_state_are_refused():
    env = FurutaTwinEnv()
    env.reset(seed=0)
    with pytest.raises(InvalidInput, match="action"):
        env.step(np.zeros(2))
    with pytest.raises(InvalidInput, match="state"):
        env.reset(options={"state": [0.0, np.nan, 0.0, 0.0]})
    with pytest.raises(InvalidInput, match="state"):
        env.reset(options={"state": [0.0, 0.0]})


def test_out_of_range_action_is_clipped():
    env = FurutaTwinEnv(twin=IDEAL)
    env.reset(seed=0)
    assert env.step(np.array([7.0]))[4]["applied_voltage_v"] == 4.0
    assert env.step(np.array([-7.0]))[4]["applied_voltage_v"] == -4.0


def test_terminates_when_the_rotor_passes_the_limit():
    task = TaskConfig()
    env = FurutaTwinEnv(task=task)
    env.reset(seed=0, options={"state": [1.5, 0.0, 6.0, 0.0]})
    for _ in range(100):
        obs, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        assert terminated == (math.cos(obs[0]) < task.rotor_limit_cos)
        if terminated:
            break
    assert terminated and not truncated
    assert math.cos(info["true_state"][0]) < -0.35   # the real rotor is out there too


def test_termination_judges_the_measured_rotor_angle():
    """The robot can only stop on what it measures: a noisy reading past the limit counts."""
    noisy = dataclasses.replace(IDEAL, angle_noise_counts=30.0)   # std 0.09 rad
    env = FurutaTwinEnv(twin=noisy)
    at_rest = math.acos(-0.4) - 0.02                              # just inside the limit
    env.reset(seed=0, options={"state": [at_rest, 0.0, 0.0, 0.0]})
    flags = [env.step(np.zeros(1, np.float32))[2] for _ in range(40)]
    assert any(flags) and not all(flags)
    assert env.true_state[0] == at_rest                           # the rotor never moved


def test_truncates_after_the_episode_length():
    env = FurutaTwinEnv()
    env.reset(seed=0)
    zero = np.zeros(1, np.float32)
    for _ in range(499):
        _, _, terminated, truncated, _ = env.step(zero)
        assert not terminated and not truncated
    _, _, terminated, truncated, info = env.step(zero)
    assert truncated and not terminated and info["tick"] == 500


def test_reset_seeding_is_reproducible():
    def run(seed):
        env = FurutaTwinEnv()
        obs, _ = env.reset(seed=seed)
        trace = [obs] + [env.step(a)[0] for a in _actions(30, seed=5)]
        return np.array(trace)

    np.testing.assert_array_equal(run(7), run(7))
    assert np.abs(run(7) - run(8)).max() > 0
    env = FurutaTwinEnv()
    first, _ = env.reset(seed=3)
    env.step(np.ones(1, np.float32))
    again, info = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    assert env.tick == 0 and np.abs(info["true_state"]).max() <= TaskConfig().reset_noise


def test_reset_to_a_given_state():
    env = FurutaTwinEnv()
    start = np.array([0.1, 3.0, -1.0, 2.0])
    obs, info = env.reset(seed=0, options={"state": start})
    np.testing.assert_array_equal(info["true_state"], start)
    np.testing.assert_allclose(obs, start, atol=0.01)   # measured: within a few counts


def test_make_env_uses_the_run_config():
    config = RunConfig(twin=IDEAL, task=TaskConfig(episode_steps=3))
    env = make_env(config)
    assert env.twin is config.twin and env.task.episode_steps == 3
    env.reset(seed=config.seed)
    assert [env.step(np.zeros(1, np.float32))[3] for _ in range(3)] == [False, False, True]


# --------------------------------------------------------------------- sensing, in detail

def test_observed_rates_are_the_robot_filter_of_the_observed_angles():
    """With ``task.velocity_estimate: filter`` the agent's rates come from the robot's filter
    run on what the encoder reported (not on the true angles), primed at reset with the true
    rates; noise alone already makes them inexact."""
    from rthcp_core.system.sensing import VelocityFilter
    actions = _actions(40, seed=6)
    noise_only = dataclasses.replace(IDEAL, angle_noise_counts=DEFAULT.angle_noise_counts)
    for twin in (DEFAULT, noise_only):
        observed, true = _rollout(twin, actions, task=TaskConfig(velocity_estimate="filter"))
        filt = VelocityFilter(TaskConfig().period_s, twin.velocity_cutoff_rad_s)
        filt.reset(observed[0, :2], true[0, 2:])
        expected = np.array([filt.update(angles) for angles in observed[1:, :2]])
        np.testing.assert_allclose(observed[1:, 2:], expected, rtol=0, atol=1e-12)
        assert np.abs(observed[1:, 2:] - true[1:, 2:]).max() > 1e-3, twin


def test_default_rates_are_the_midpoint_estimate_of_the_observed_angles():
    """By default the rates are the host's midpoint estimate from the reported angles and
    the voltage commanded over each tick: the twin's own filter plays no part."""
    from rthcp_core.system.sensing import MidpointVelocityEstimator
    actions = _actions(40, seed=6)
    observed, true = _rollout(DEFAULT, actions)
    unfiltered, _ = _rollout(dataclasses.replace(DEFAULT, velocity_cutoff_rad_s=0.0), actions)
    np.testing.assert_array_equal(observed, unfiltered)
    estimator = MidpointVelocityEstimator(FurutaParams(), TaskConfig().period_s)
    estimator.reset(observed[0, :2])
    expected = np.array([estimator.update(angles, voltage_v=TaskConfig().max_voltage_v * a[0])
                         for angles, a in zip(observed[1:, :2], actions)])
    np.testing.assert_allclose(observed[1:, 2:], expected, rtol=0, atol=1e-12)
    assert np.abs(observed[1:, 2:] - true[1:, 2:]).max() > 1e-3


def test_default_twin_reports_whole_encoder_counts():
    """Noise perturbs the angle before the encoder counts it: readings stay on the grid."""
    observed, _ = _rollout(DEFAULT, _actions(20, seed=7))
    counts = observed[:, :2] / (2.0 * math.pi / DEFAULT.encoder_counts)
    np.testing.assert_allclose(counts, np.rint(counts), rtol=0, atol=1e-9)


def test_angle_noise_is_in_counts_of_the_configured_encoder_and_independent_per_angle():
    coarse = dataclasses.replace(IDEAL, encoder_counts=512, angle_noise_counts=30.0)
    observed, true = _rollout(coarse, _actions(40, seed=8))
    error_counts = (observed[1:, :2] - true[1:, :2]) / (2.0 * math.pi / 512)
    assert 20.0 < error_counts.std() < 40.0       # 30 counts of a 512-count encoder
    assert abs(np.corrcoef(error_counts[:, 0], error_counts[:, 1])[0, 1]) < 0.5


def test_reward_is_paid_on_the_measured_state_and_the_clipped_action():
    from rthcp_core.system import task as task_fn
    env = FurutaTwinEnv()
    env.reset(seed=0, options={"state": SWING})
    actions = np.random.default_rng(9).uniform(-3.0, 3.0, size=(30, 1))
    for a in actions:
        obs, reward, _, _, _ = env.step(a)
        clipped = float(np.clip(a[0], -1.0, 1.0))
        assert reward == pytest.approx(float(task_fn.reward(obs, clipped)), rel=1e-12)


def test_rotor_dry_friction_does_not_depend_on_the_sliding_speed():
    """Coulomb friction: once sliding (|theta_dot| >> 0.05 rad/s) the rotor loses the same
    speed per tick whether it turns slowly or fast."""
    params = FurutaParams(back_emf_v_s_per_rad=0.0)
    dry = dataclasses.replace(IDEAL, rotor_coulomb_nm=DEFAULT.rotor_coulomb_nm)
    losses = []
    for speed in (0.6, 2.4):
        _, true = _rollout(dry, np.zeros((1, 1), np.float32), np.array([0.0, 0.0, speed, 0.0]),
                           params)
        losses.append(speed - true[1, 2])
    assert losses[0] > 0.1
    assert losses[0] == pytest.approx(losses[1], rel=0.01)
