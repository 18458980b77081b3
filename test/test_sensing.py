"""Encoder counts <-> radians (with sign) and the velocity filter's discrete law."""
import math

import numpy as np
import pytest

from rthcp_core.sensing import Encoder, VelocityFilter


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
