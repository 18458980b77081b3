"""What the robot measures: quadrature encoder counts and the velocity filter.

The robot has no velocity sensor: rates come from a discrete-time filter of the encoder
angles. The twin and the serial bridge both use these classes, so the learner sees the
same kind of signal in simulation and on the hardware.
"""
from __future__ import annotations

import math

import numpy as np

from rthcp_core.config import VELOCITY_ESTIMATES


class Encoder:
    """Counts <-> radians for an encoder with ``counts_per_rev`` counts and a sign."""

    def __init__(self, counts_per_rev: int = 2048, sign: int = 1):
        if counts_per_rev <= 0:
            raise ValueError(f"counts_per_rev = {counts_per_rev!r}: must be > 0")
        if sign not in (1, -1):
            raise ValueError(f"sign = {sign!r}: must be 1 or -1")
        self.counts_per_rev = counts_per_rev
        self.sign = sign
        self.rad_per_count = 2.0 * math.pi / counts_per_rev

    def to_radians(self, counts):
        return self.sign * np.asarray(counts, dtype=float) * self.rad_per_count

    def to_counts(self, radians):
        """The count a real encoder would report for ``radians`` (rounded to the nearest)."""
        return np.rint(self.sign * np.asarray(radians, dtype=float) / self.rad_per_count)

    def quantise(self, radians):
        return self.to_radians(self.to_counts(radians))


class VelocityFilter:
    """Finite difference of angles through a first-order low-pass (cutoff in rad/s).

    v_k = a v_{k-1} + (1 - a) (q_k - q_{k-1}) / dt with a = exp(-cutoff * dt): the discrete
    form of the derivative-plus-low-pass filter ``cutoff s / (s + cutoff)`` that Quanser-class
    firmware applies to encoder angles. A cutoff of 0 means "plain finite difference".
    """

    def __init__(self, period_s: float, cutoff_rad_s: float, size: int = 2):
        if period_s <= 0:
            raise ValueError(f"period_s = {period_s!r}: must be > 0")
        if cutoff_rad_s < 0:
            raise ValueError(f"cutoff_rad_s = {cutoff_rad_s!r}: must be >= 0")
        self.period_s = period_s
        self.cutoff_rad_s = cutoff_rad_s
        self.smoothing = math.exp(-cutoff_rad_s * period_s) if cutoff_rad_s > 0 else 0.0
        self.size = size
        self.reset(np.zeros(size))

    def reset(self, angles, velocities=None) -> None:
        self._last = np.array(angles, dtype=float)
        self._velocity = np.zeros(self.size) if velocities is None \
            else np.array(velocities, dtype=float)

    def update(self, angles, elapsed_s: float | None = None,
               voltage_v: float | None = None) -> np.ndarray:
        """``elapsed_s``: measured time since the last update, when a tick was lost.
        ``voltage_v`` is not used: the filter sees angles only (MidpointVelocityEstimator
        takes the same arguments and uses it)."""
        angles = np.asarray(angles, dtype=float)
        dt = self.period_s if elapsed_s is None else elapsed_s
        if dt <= 0:
            raise ValueError(f"elapsed_s = {elapsed_s!r}: must be > 0")
        smoothing = self.smoothing if elapsed_s is None or self.cutoff_rad_s == 0 \
            else math.exp(-self.cutoff_rad_s * dt)
        raw = (angles - self._last) / dt
        self._velocity = smoothing * self._velocity + (1.0 - smoothing) * raw
        self._last = angles.copy()
        return self._velocity.copy()


class MidpointVelocityEstimator:
    """Rates at the newest encoder angles from the last two, advanced with the prior.

    A finite difference of two angles (or any filter of one) is the mean rate over the
    tick: the rate half a tick ago. Balancing at d >= 2 is lost on that lag (docs/design.md,
    "Rates from the midpoint estimator"). This estimator takes the finite difference as the rate at the
    tick's midpoint and adds half a tick of the analytic prior's acceleration there, under
    the voltage commanded over the tick. What is left is the prior's error over half a
    tick and the encoders' quantisation: on the twin the mean rate error is about a third
    of the default filter's (``test_sensing``). Same interface as VelocityFilter; the
    voltage is required.
    """

    def __init__(self, params, period_s: float):
        from rthcp_core.system import physics  # it imports torch: only for those who use it

        if period_s <= 0:
            raise ValueError(f"period_s = {period_s!r}: must be > 0")
        self.period_s = period_s
        self._physics = physics
        self._coefficients = physics.coefficients(params)
        self.reset(np.zeros(2))

    def reset(self, angles, velocities=None) -> None:
        """``velocities`` is not needed: each estimate comes from the last two angles."""
        self._last = np.array(angles, dtype=float)

    def update(self, angles, elapsed_s: float | None = None,
               voltage_v: float | None = None) -> np.ndarray:
        """``voltage_v``: the command held since the last angles (required); ``elapsed_s``:
        the measured time since them, when a tick was lost."""
        if voltage_v is None:
            raise ValueError("MidpointVelocityEstimator.update needs the voltage held over "
                             "the tick (voltage_v)")
        angles = np.asarray(angles, dtype=float)
        dt = self.period_s if elapsed_s is None else elapsed_s
        if dt <= 0:
            raise ValueError(f"elapsed_s = {elapsed_s!r}: must be > 0")
        mean_rate = (angles - self._last) / dt
        mid_alpha = 0.5 * (angles[1] + self._last[1])
        c, physics = self._coefficients, self._physics
        theta_ddot, alpha_ddot = physics.accelerations(
            mid_alpha, mean_rate[0], mean_rate[1],
            physics.motor_torque(float(voltage_v), mean_rate[0], c), 0.0, c)
        self._last = angles.copy()
        return mean_rate + 0.5 * dt * np.array([theta_ddot, alpha_ddot])


def rate_estimator(kind: str, period_s: float, cutoff_rad_s: float, params):
    """The velocity estimator ``TaskConfig.velocity_estimate`` names: the twin and the serial
    backend build theirs here, so the headless runs and the robot see the same kind of rates."""
    if kind == "filter":
        return VelocityFilter(period_s, cutoff_rad_s)
    if kind == "midpoint":
        return MidpointVelocityEstimator(params, period_s)
    raise ValueError(f"velocity_estimate = {kind!r}: must be one of {VELOCITY_ESTIMATES}")
