"""The simulated twin of the Furuta pendulum: a Gymnasium environment.

The twin stands in for the robot. Its true dynamics are the same equations as the analytic
prior (``physics.accelerations``), but with the parameters mis-scaled and with the effects
the prior leaves out, each a named term of ``TwinConfig`` that is off when set to 0:

    rotor torque    = motor(lagged voltage, theta_dot)
                      - rotor_viscous_nms * theta_dot
                      - rotor_coulomb_nm * tanh(theta_dot / COULOMB_SMOOTHING_RAD_S)
                      - cable_stiffness_nm_per_rad * theta      (encoder cable, pulls to centre)
                      - cable_damping_nms * theta_dot           (encoder cable)
    pendulum torque = - pendulum_viscous_nms * alpha_dot
                      - pendulum_coulomb_nm * tanh(alpha_dot / COULOMB_SMOOTHING_RAD_S)
    lagged voltage  : first order, time constant actuator_lag_s, towards the command

integrated with RK4 (``physics.rk4_step``, as the prior) at ``period_s / substeps``, the
voltage held within each substep. The agent observes what the robot would: encoder-quantised,
noisy angles and the rates ``task.velocity_estimate`` names: by default the host's estimate
from those angles (``sensing.MidpointVelocityEstimator``, as the serial backend forms it),
or with ``filter`` the robot's velocity filter. With ``TwinConfig.ideal()`` every term is
off and the observation is the exact state, so the twin then reproduces
``physics.prior_step`` at equal substeps (the tests hold it to that).
"""
from __future__ import annotations

import math

import gymnasium
import numpy as np

from rthcp_core.config import FurutaParams, RunConfig, TaskConfig, TwinConfig
from rthcp_core.system import task as task_fn
from rthcp_core.system.physics import accelerations, coefficients, motor_torque, rk4_step
from rthcp_core.system.sensing import Encoder, rate_estimator
from rthcp_core.validation import InvalidInput, require_finite

#: velocity scale (rad/s) of the smooth Coulomb sign tanh(v / eps). Smaller is closer to a
#: true sign but stiffer; at the default 2 ms substep and friction RK4 stays well inside its
#: stability region for eps = 0.05.
COULOMB_SMOOTHING_RAD_S = 0.05


class FurutaTwinEnv(gymnasium.Env):
    """Furuta pendulum swing-up with the robot's unmodeled effects and sensing.

    Observation: (theta, alpha, theta_dot, alpha_dot) as measured, float64, unwrapped angles.
    Action: normalised a in [-1, 1] (float32); the motor gets ``task.max_voltage_v * a``.
    ``info["true_state"]`` carries the exact state for analysis; the reward and termination
    use the measured state, because that is all the robot can compute them from.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: TaskConfig | None = None, params: FurutaParams | None = None,
                 twin: TwinConfig | None = None):
        self.task = task if task is not None else TaskConfig()
        self.params = params if params is not None else FurutaParams()   # what the prior knows
        self.twin = twin if twin is not None else TwinConfig()
        self.true_params = self.params.scaled(self.twin.param_errors)    # what the twin obeys
        self.substep_s = self.task.period_s / self.twin.substeps
        # Lag factor per substep, exp(-h / T): the exact discretisation of dv/dt = (u - v) / T.
        lag_s = self.twin.actuator_lag_s
        self._lag_keep = math.exp(-self.substep_s / lag_s) if lag_s > 0 else 0.0
        self._encoder = Encoder(self.twin.encoder_counts) if self.twin.encoder_counts else None
        # Noise is specified in counts; with exact angles a count means 2 pi / 2048 rad.
        self._noise_rad = (self.twin.angle_noise_counts * 2.0 * math.pi
                           / (self.twin.encoder_counts or 2048))
        # sensing switched off (TwinConfig.ideal()): the exact rates, whichever estimator
        # the task names, so the ideal twin observes the exact state
        self._exact_velocities = (self.twin.velocity_cutoff_rad_s == 0
                                  and self.twin.encoder_counts == 0
                                  and self.twin.angle_noise_counts == 0)
        # the task's rates: the host's midpoint estimate (from the prior) or the robot's filter
        self._rates = rate_estimator(self.task.velocity_estimate, self.task.period_s,
                                     self.twin.velocity_cutoff_rad_s, self.params)

        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(4,),
                                                      dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

        self._state = [0.0, 0.0, 0.0, 0.0]   # true (theta, alpha, theta_dot, alpha_dot)
        self._voltage_v = 0.0                # lagged voltage at the motor
        self.applied_voltage_v = 0.0         # its mean over the last tick
        self.tick = 0
        self._obs = np.zeros(4)

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "state" in options:
            state = np.asarray(options["state"], dtype=float).reshape(-1)
            if state.shape != (4,):
                raise InvalidInput(f"options['state'] = {options['state']!r}: must have 4 "
                                   "entries (theta, alpha, theta_dot, alpha_dot)")
            require_finite("options['state']", state)
        else:
            state = task_fn.initial_state(self.np_random, self.task)
        self._state = [float(x) for x in state]
        self._voltage_v = 0.0
        self.applied_voltage_v = 0.0
        self.tick = 0
        angles = self._measure_angles()
        # Prime the filter as if it had been running: it reports the true rates at reset.
        self._rates.reset(angles, self._state[2:])
        self._obs = self._observe(angles, first=True)
        return self._obs.copy(), {"true_state": self.true_state}

    def step(self, action):
        require_finite("action", action)
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (1,):
            raise InvalidInput(f"action = {action!r}: must hold exactly one value")
        a = min(max(float(a[0]), -1.0), 1.0)
        command_v = self.task.max_voltage_v * a
        self._integrate(command_v)
        self.tick += 1

        self._obs = self._observe(self._measure_angles(), command_v)
        obs = self._obs.copy()
        reward = float(task_fn.reward(obs, a))
        terminated = bool(task_fn.terminated(obs, self.task))
        truncated = self.tick >= self.task.episode_steps
        info = {"true_state": self.true_state, "applied_voltage_v": self.applied_voltage_v,
                "tick": self.tick}
        return obs, reward, terminated, truncated, info

    @property
    def true_state(self) -> np.ndarray:
        return np.array(self._state)

    # ------------------------------------------------------------------ dynamics

    def _integrate(self, command_v: float) -> None:
        """One control period of the true dynamics, holding the command (zero-order hold)."""
        tw, h = self.twin, self.substep_s
        p = coefficients(self.true_params)
        keep = self._lag_keep
        theta, alpha, theta_dot, alpha_dot = self._state
        voltage_v = self._voltage_v
        voltage_sum_v = 0.0
        def accel(theta, alpha, theta_dot, alpha_dot):
            rotor_nm = (motor_torque(voltage_v, theta_dot, p)
                        - tw.rotor_viscous_nms * theta_dot
                        - tw.rotor_coulomb_nm * math.tanh(theta_dot / COULOMB_SMOOTHING_RAD_S)
                        - tw.cable_stiffness_nm_per_rad * theta
                        - tw.cable_damping_nms * theta_dot)
            pendulum_nm = (- tw.pendulum_viscous_nms * alpha_dot
                           - tw.pendulum_coulomb_nm
                           * math.tanh(alpha_dot / COULOMB_SMOOTHING_RAD_S))
            theta_ddot, alpha_ddot = accelerations(alpha, theta_dot, alpha_dot, rotor_nm,
                                                   pendulum_nm, p)
            return float(theta_ddot), float(alpha_ddot)

        for _ in range(tw.substeps):
            voltage_v = command_v + keep * (voltage_v - command_v)   # keep = 0: no lag
            voltage_sum_v += voltage_v
            theta, alpha, theta_dot, alpha_dot = rk4_step(accel, theta, alpha, theta_dot,
                                                          alpha_dot, h)
        self._state = [theta, alpha, theta_dot, alpha_dot]
        self._voltage_v = voltage_v
        self.applied_voltage_v = voltage_sum_v / tw.substeps

    # ------------------------------------------------------------------ sensing

    def _measure_angles(self) -> np.ndarray:
        """Encoder angles: true angles plus Gaussian noise, then rounded to whole counts."""
        angles = np.array(self._state[:2])
        if self._noise_rad > 0:
            angles = angles + self.np_random.normal(0.0, self._noise_rad, size=2)
        if self._encoder is not None:
            angles = self._encoder.quantise(angles)
        return angles

    def _observe(self, angles: np.ndarray, command_v: float = 0.0,
                 first: bool = False) -> np.ndarray:
        """``command_v``: the voltage commanded over the last tick. A host knows it (the
        midpoint estimator uses it), but not the actuator lag or the parameter errors."""
        if self._exact_velocities or first:   # at reset: the primed filter's output
            velocities = self._state[2:]
        else:
            velocities = self._rates.update(angles, voltage_v=command_v)
        return np.array([angles[0], angles[1], velocities[0], velocities[1]])


def make_env(config: RunConfig) -> FurutaTwinEnv:
    """The twin a run describes; seed it with ``env.reset(seed=config.seed)``."""
    return FurutaTwinEnv(config.task, config.physics, config.twin)
