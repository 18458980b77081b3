"""Safety for every backend, in one place: what may reach the motor, and the homing routine.

The bridge passes every state it reads through ``SafetyLayer.check_state`` and every
command through ``SafetyLayer.filter_command``, and each tick writes ``SafetyLayer.output``
to the backend. A trip (rotor past its limit, a joint too fast) forces 0 V and tells the
bridge to end the episode; it stays latched until the state is back inside a smaller
re-arm region (hysteresis: the rotor within rotor_rearm_rad and both joints below
velocity_rearm_fraction of their limits, whichever limit tripped), so a rotor hovering at
the limit cannot chatter the motor.

Sign convention (physics.motor_torque): a positive voltage drives theta negative, so a
voltage with the sign of theta pushes the rotor back towards the centre.
"""
from __future__ import annotations

import math
from collections import Counter
from typing import NamedTuple

import numpy as np

from rthcp_core.config import SafetyConfig
from rthcp_core.validation import InvalidInput

ROTOR_LIMIT = "rotor_limit"
VELOCITY_LIMIT = "velocity_limit"
OVER_VOLTAGE = "over_voltage"
COMMAND_TIMEOUT = "command_timeout"
NON_FINITE = "non_finite"


def _pair(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float).reshape(-1)
    if array.shape != (2,):
        raise InvalidInput(f"{name} = {value!r}: must hold (rotor, pendulum)")
    return array


class SafetyLayer:
    """Clamp, limits with hysteresis and the command timeout; counts every trip in ``trips``.

    Ticks are the device's (Sample.seq): a command older than ``command_timeout_ticks``
    ticks is no longer applied.
    """

    def __init__(self, config: SafetyConfig | None = None):
        self.config = config if config is not None else SafetyConfig()
        self.trips: Counter[str] = Counter()
        self._rotor_tripped = False
        self._velocity_tripped = False
        self._state_non_finite = False
        self._theta = 0.0
        self._held_v = 0.0
        self._held_homing = False
        self._last_command_tick: int | None = None
        self._timed_out = False

    @property
    def tripped(self) -> str | None:
        """The latched trip that currently forces 0 V (policy commands), if any."""
        if self._state_non_finite:
            return NON_FINITE
        if self._rotor_tripped:
            return ROTOR_LIMIT
        if self._velocity_tripped:
            return VELOCITY_LIMIT
        return None

    def check_state(self, angles, velocities) -> str | None:
        """Update the latched trips from a measured state; the active trip or None.

        Anything but None means the episode must terminate now.
        """
        c = self.config
        angles, velocities = _pair("angles", angles), _pair("velocities", velocities)
        was = self.tripped
        if not (np.isfinite(angles).all() and np.isfinite(velocities).all()):
            if not self._state_non_finite:
                self.trips[NON_FINITE] += 1
            self._state_non_finite = True
        else:
            self._state_non_finite = False
            theta = abs(float(angles[0]))
            self._theta = float(angles[0])
            limits = np.array([c.rotor_velocity_limit_rad_s, c.pendulum_velocity_limit_rad_s])
            speed = np.abs(velocities)
            if theta > c.rotor_limit_rad and not self._rotor_tripped:
                self._rotor_tripped = True
                self.trips[ROTOR_LIMIT] += 1
            if (speed > limits).any() and not self._velocity_tripped:
                self._velocity_tripped = True
                self.trips[VELOCITY_LIMIT] += 1
            # one re-arm region for every trip: the rotor back inside AND the joints slow
            # (the config makes it disjoint from both limits, so no trip re-arms at once)
            if theta < c.rotor_rearm_rad and (speed < c.velocity_rearm_fraction * limits).all():
                self._rotor_tripped = self._velocity_tripped = False
        now = self.tripped
        if now is not None and was is None:
            self._held_v, self._held_homing = 0.0, False
        return now

    def filter_command(self, voltage_v: float, now_tick: int,
                       homing: bool = False) -> tuple[float, str | None]:
        """The voltage a command may apply, and why it was changed (None: unchanged).

        ``homing=True`` marks HomingRoutine output: it is clamped to the homing limit and,
        while the rotor limit is tripped, passed only if it pushes the rotor back inwards.
        Every other command is 0 V while a trip is latched.
        """
        c = self.config
        self._last_command_tick = int(now_tick)
        self._timed_out = False
        reason: str | None = None
        v = float(voltage_v) if isinstance(voltage_v, (int, float, np.floating)) else math.nan
        if not math.isfinite(v):
            self.trips[NON_FINITE] += 1
            v, reason = 0.0, NON_FINITE
        elif abs(v) > c.max_voltage_v:
            self.trips[OVER_VOLTAGE] += 1
            reason = OVER_VOLTAGE
            v = math.copysign(c.max_voltage_v, v) if c.over_voltage == "clamp" else 0.0
        tripped = self.tripped
        if homing:
            v = max(-c.homing_max_voltage_v, min(c.homing_max_voltage_v, v))
            if tripped == NON_FINITE or (self._rotor_tripped and v * self._theta <= 0.0):
                v, reason = 0.0, tripped
        elif tripped is not None:
            v, reason = 0.0, tripped
        self._held_v, self._held_homing = v, homing
        return v, reason

    def output(self, now_tick: int) -> tuple[float, str | None]:
        """The voltage to write this tick: the held command, or 0 V and the reason."""
        last = self._last_command_tick
        if last is None or not 0 <= int(now_tick) - last <= self.config.command_timeout_ticks:
            if last is not None and not self._timed_out:
                self.trips[COMMAND_TIMEOUT] += 1
            self._timed_out = last is not None
            self._held_v = 0.0
            return 0.0, COMMAND_TIMEOUT
        tripped = self.tripped
        if tripped is not None and not self._held_homing:
            return 0.0, tripped
        return self._held_v, None

    def clear_command(self) -> None:
        """Forget the held command (a new episode, a reset backend): 0 V until the next."""
        self._held_v, self._held_homing = 0.0, False
        self._last_command_tick = None
        self._timed_out = False


class HomingStep(NamedTuple):
    voltage_v: float
    done: bool
    phase: str       # "centre", "settle", "done" or "timeout"


class HomingRoutine:
    """Between episodes on the real device: rotor back to centre, then wait for the pendulum.

    A gentle PD (V = kp theta + kd theta_dot, clamped to homing_max_voltage_v) centres the
    rotor and keeps holding it there while the pendulum swings out; the routine is done once
    the pendulum has hung still (|alpha mod 2 pi| and |alpha_dot| below their thresholds) for
    settle_ticks consecutive ticks with the rotor centred. After homing_timeout_s it gives up
    with 0 V and phase "timeout".
    """

    def __init__(self, config: SafetyConfig | None = None, period_s: float = 0.02):
        if not period_s > 0:
            raise InvalidInput(f"period_s = {period_s!r}: must be > 0")
        self.config = config if config is not None else SafetyConfig()
        self.period_s = period_s
        self.max_ticks = int(math.ceil(self.config.homing_timeout_s / period_s))
        self.reset()

    def reset(self) -> None:
        self.ticks = 0
        self.phase = "centre"
        self._settled_ticks = 0

    @property
    def succeeded(self) -> bool:
        return self.phase == "done"

    def step(self, angles, velocities) -> HomingStep:
        c = self.config
        angles, velocities = _pair("angles", angles), _pair("velocities", velocities)
        if self.phase in ("done", "timeout"):
            return HomingStep(0.0, True, self.phase)
        if not (np.isfinite(angles).all() and np.isfinite(velocities).all()):
            raise InvalidInput(f"HomingRoutine.step: non-finite state {angles}, {velocities}")
        self.ticks += 1
        if self.ticks > self.max_ticks:
            self.phase = "timeout"
            return HomingStep(0.0, True, self.phase)
        theta, alpha = float(angles[0]), float(angles[1])
        theta_dot, alpha_dot = float(velocities[0]), float(velocities[1])
        voltage = c.homing_kp_v_per_rad * theta + c.homing_kd_v_s_per_rad * theta_dot
        voltage = max(-c.homing_max_voltage_v, min(c.homing_max_voltage_v, voltage))
        centred = abs(theta) < c.homing_tolerance_rad and \
            abs(theta_dot) < c.homing_rate_tolerance_rad_s
        if self.phase == "centre":
            if centred:
                self.phase = "settle"
            return HomingStep(voltage, False, self.phase)
        hanging = abs(math.remainder(alpha, 2.0 * math.pi)) < c.settle_angle_rad and \
            abs(alpha_dot) < c.settle_rate_rad_s
        self._settled_ticks = self._settled_ticks + 1 if (hanging and centred) else 0
        if self._settled_ticks >= c.settle_ticks:
            self.phase = "done"
            return HomingStep(0.0, True, self.phase)
        return HomingStep(voltage, False, self.phase)
