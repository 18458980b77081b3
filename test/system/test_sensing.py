"""Encoder counts <-> radians (with sign), the velocity filter's discrete law, and the
midpoint estimator that replaces the filter with ``task.velocity_estimate: midpoint``."""
import math

import numpy as np
import pytest

from rthcp_core.config import FurutaParams, RunConfig
from rthcp_core.system.sensing import (Encoder, MidpointVelocityEstimator, VelocityFilter,
                                       rate_estimator)
from rthcp_core.system.twin import make_env


def test_encoder_converts_with_its_sign_and_rounds_to_the_nearest_count():
    plain, flipped = Encoder(2048), Encoder(2048, sign=-1)
    assert plain.to_radians(512) == pytest.approx(math.pi / 2)
    assert flipped.to_radians(512) == pytest.approx(-math.pi / 2)
    np.testing.assert_array_equal(flipped.to_counts([math.pi / 2, -math.pi]), [-512, 1024])
    step = 2 * math.pi / 2048
    np.testing.assert_array_equal(plain.to_counts([0.4 * step, 0.6 * step, -0.6 * step]),
                                  [0, 1, -1])
    assert flipped.quantise(0.6 * step) == pytest.approx(step)   # sign cancels round trip


@pytest.mark.parametrize("kwargs, match", [({"counts_per_rev": 0}, "counts_per_rev"),
                                           ({"sign": 2}, "sign")])
def test_encoder_refuses_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Encoder(**kwargs)


def test_velocity_filter_follows_its_discrete_law():
    """v_k = a v_{k-1} + (1 - a) (q_k - q_{k-1}) / dt, a = exp(-cutoff dt)."""
    dt, cutoff, rate = 0.02, 40.0, 3.0
    a = math.exp(-cutoff * dt)
    filt = VelocityFilter(dt, cutoff)
    v1 = filt.update([rate * dt, -rate * dt])
    np.testing.assert_allclose(v1, [(1 - a) * rate, -(1 - a) * rate])
    v2 = filt.update([2 * rate * dt, -2 * rate * dt])
    np.testing.assert_allclose(v2, [(1 - a * a) * rate, -(1 - a * a) * rate])
    # a lost tick: the measured elapsed time sets both the difference and the smoothing
    a3 = math.exp(-cutoff * 3 * dt)
    v3 = filt.update([2 * rate * dt + 0.3, 0.0], elapsed_s=3 * dt)
    np.testing.assert_allclose(v3, a3 * v2 + (1 - a3) * np.array([0.3, 2 * rate * dt])
                               / (3 * dt))


def test_zero_cutoff_is_the_plain_finite_difference_and_reset_sets_the_state():
    filt = VelocityFilter(0.01, 0.0)
    np.testing.assert_allclose(filt.update([0.02, -0.01]), [2.0, -1.0])
    np.testing.assert_allclose(filt.update([0.02, 0.0], elapsed_s=0.02), [0.0, 0.5])
    filt.reset([1.0, 1.0])
    np.testing.assert_allclose(filt.update([1.01, 1.0]), [1.0, 0.0])
    smooth = VelocityFilter(0.02, 40.0)
    smooth.reset([1.0, 1.0], velocities=[5.0, 6.0])          # resumes from these rates
    np.testing.assert_allclose(smooth.update([1.0, 1.0]),
                               math.exp(-40.0 * 0.02) * np.array([5.0, 6.0]))


def test_velocity_filter_refuses_bad_arguments():
    with pytest.raises(ValueError, match="period_s"):
        VelocityFilter(0.0, 1.0)
    with pytest.raises(ValueError, match="cutoff_rad_s"):
        VelocityFilter(0.02, -1.0)
    with pytest.raises(ValueError, match="elapsed_s"):
        VelocityFilter(0.02, 1.0).update([0.0, 0.0], elapsed_s=0.0)


def _rate_errors(velocity_estimate: str, ticks: int = 600) -> np.ndarray:
    """Mean |measured - true| rate per joint on the default twin (every effect on) under
    seeded random voltages, episodes restarted when they end."""
    config = RunConfig()
    config.task.velocity_estimate = velocity_estimate
    env = make_env(config)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    errors = []
    for k in range(ticks):
        obs, _, terminated, truncated, info = env.step([rng.uniform(-1, 1)])
        errors.append(np.abs(obs[2:] - info["true_state"][2:]))
        if terminated or truncated:
            env.reset(seed=k + 1)
    return np.mean(errors, axis=0)


def test_midpoint_rates_lag_less_than_the_robots_filter_on_the_twin():
    # the filter's rates are the mean over the last tick, half a tick old at best; the
    # midpoint estimate advances that mean with the prior (measured: 0.32 vs 0.90 rad/s
    # rotor, 0.32 vs 1.17 pendulum)
    filtered, midpoint = _rate_errors("filter"), _rate_errors("midpoint")
    assert (midpoint < 0.5 * filtered).all(), (midpoint, filtered)


def test_midpoint_estimate_is_the_mean_rate_plus_half_a_tick_of_the_priors_acceleration():
    from rthcp_core.system.physics import accelerations, coefficients, motor_torque
    params = FurutaParams()
    estimator = MidpointVelocityEstimator(params, 0.02)
    estimator.reset([0.10, 3.00])
    rates = estimator.update([0.12, 3.05], voltage_v=2.0)
    mean_rate = np.array([1.0, 2.5])
    c = coefficients(params)
    acc = accelerations(3.025, 1.0, 2.5, motor_torque(2.0, 1.0, c), 0.0, c)
    np.testing.assert_allclose(rates, mean_rate + 0.01 * np.array(acc))
    # over a lost tick the measured time is used, as the filter does
    later = estimator.update([0.16, 3.15], elapsed_s=0.04, voltage_v=0.0)
    acc = accelerations(3.10, 1.0, 2.5, motor_torque(0.0, 1.0, c), 0.0, c)
    np.testing.assert_allclose(later, mean_rate + 0.02 * np.array(acc))


def test_rate_estimators_refuse_what_they_cannot_use():
    with pytest.raises(ValueError, match="voltage_v"):
        MidpointVelocityEstimator(FurutaParams(), 0.02).update([0.0, 0.0])
    with pytest.raises(ValueError, match="elapsed_s"):
        MidpointVelocityEstimator(FurutaParams(), 0.02).update([0.0, 0.0], 0.0, voltage_v=1.0)
    with pytest.raises(ValueError, match="period_s"):
        MidpointVelocityEstimator(FurutaParams(), 0.0)
    with pytest.raises(ValueError, match="velocity_estimate = 'kalman'"):
        rate_estimator("kalman", 0.02, 50.0, FurutaParams())
    assert isinstance(rate_estimator("filter", 0.02, 50.0, FurutaParams()), VelocityFilter)
