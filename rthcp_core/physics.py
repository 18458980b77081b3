"""Furuta pendulum equations of motion (paper Sec. IV-A), written once for numpy and torch.

State s = (theta, alpha, theta_dot, alpha_dot): theta the rotor angle (0 = centre), alpha the
pendulum angle (0 = hanging, +-pi = upright). The same functions serve the simulated twin
(numpy, one state) and the analytic prior inside the hybrid model and the planner (torch,
a batch): there is exactly one copy of the physics. The 2x2 mass matrix is inverted in
closed form, so a batch of any size costs a fixed number of element-wise operations.
"""
from __future__ import annotations

import numpy as np
import torch

from rthcp_core.config import FurutaParams


def _ops(x):
    return torch if isinstance(x, torch.Tensor) else np


def motor_torque(voltage_v, theta_dot, p: FurutaParams):
    """Motor torque on the rotor, tau = k_t (-V - k_m theta_dot) / R_m (facts.md sign)."""
    return p.torque_constant_nm_per_a * (-voltage_v - p.back_emf_v_s_per_rad * theta_dot) \
        / p.motor_resistance_ohm


def accelerations(alpha, theta_dot, alpha_dot, rotor_torque_nm, pendulum_torque_nm,
                  p: FurutaParams):
    """(theta_ddot, alpha_ddot) = M(alpha)^-1 ((tau_r, tau_p) - N - G).

    ``rotor_torque_nm`` already contains the motor; the twin adds friction and cable torques
    to it and ``pendulum_torque_nm`` (pass 0 for the frictionless prior).
    """
    xp = _ops(alpha)
    sin_a, cos_a = xp.sin(alpha), xp.cos(alpha)
    mp, lr, lp = p.pendulum_mass_kg, p.rotor_length_m, p.pendulum_length_m
    half_mp_lp = 0.5 * mp * lp
    m11 = p.rotor_inertia_kgm2 + 0.25 * mp * lp * lp * sin_a * sin_a
    m12 = 0.5 * mp * lr * lp * cos_a
    m22 = p.pendulum_inertia_kgm2
    n1 = half_mp_lp * sin_a * (lp * theta_dot * alpha_dot * cos_a - lr * alpha_dot * alpha_dot)
    n2 = half_mp_lp * sin_a * (-0.5 * lp * theta_dot * theta_dot * cos_a)
    g2 = half_mp_lp * p.gravity_m_s2 * sin_a
    f1 = rotor_torque_nm - n1
    f2 = pendulum_torque_nm - n2 - g2
    det = m11 * m22 - m12 * m12
    theta_ddot = (m22 * f1 - m12 * f2) / det
    alpha_ddot = (m11 * f2 - m12 * f1) / det
    return theta_ddot, alpha_ddot


def rk4_step(accel, theta, alpha, theta_dot, alpha_dot, h: float):
    """One classical Runge-Kutta step of the mechanics.

    ``accel(theta, alpha, theta_dot, alpha_dot) -> (theta_ddot, alpha_ddot)``. RK4 rather
    than the reference's semi-implicit Euler: with an alpha-dependent mass matrix Euler is
    not symplectic and bleeds a third of a large swing's energy in 5 s even at 500 Hz,
    which would be an integrator artefact posing as physics (in the twin) or as model error
    (in the prior). Works on Python floats, numpy arrays and torch tensors alike.
    """
    def shifted(k, scale):
        return (theta + scale * k[0], alpha + scale * k[1],
                theta_dot + scale * k[2], alpha_dot + scale * k[3])

    k1 = (theta_dot, alpha_dot, *accel(theta, alpha, theta_dot, alpha_dot))
    s2 = shifted(k1, 0.5 * h)
    k2 = (s2[2], s2[3], *accel(*s2))
    s3 = shifted(k2, 0.5 * h)
    k3 = (s3[2], s3[3], *accel(*s3))
    s4 = shifted(k3, h)
    k4 = (s4[2], s4[3], *accel(*s4))
    sixth = h / 6.0
    return tuple(x + sixth * (a + 2 * b + 2 * c + d)
                 for x, a, b, c, d in zip((theta, alpha, theta_dot, alpha_dot), k1, k2, k3, k4))


def prior_step(state: torch.Tensor, voltage_v: torch.Tensor, p: FurutaParams, period_s: float,
               substeps: int = 1) -> torch.Tensor:
    """The analytic prior: the frictionless model, RK4 over one control period.

    ``state`` is (..., 4) and ``voltage_v`` (...,) or (..., 1); returns the next state (..., 4).
    The voltage is held for the period (zero-order hold, as the motor driver does).
    """
    if voltage_v.dim() == state.dim():
        voltage_v = voltage_v[..., 0]

    def accel(theta, alpha, theta_dot, alpha_dot):
        return accelerations(alpha, theta_dot, alpha_dot, motor_torque(voltage_v, theta_dot, p),
                             0.0, p)

    components = state.unbind(-1)
    h = period_s / substeps
    for _ in range(substeps):
        components = rk4_step(accel, *components, h)
    return torch.stack(components, dim=-1)


def mechanical_energy(state, p: FurutaParams):
    """Kinetic + potential energy (J), potential 0 with the pendulum hanging."""
    xp = _ops(state)
    alpha, theta_dot, alpha_dot = state[..., 1], state[..., 2], state[..., 3]
    sin_a, cos_a = xp.sin(alpha), xp.cos(alpha)
    mp, lr, lp = p.pendulum_mass_kg, p.rotor_length_m, p.pendulum_length_m
    m11 = p.rotor_inertia_kgm2 + 0.25 * mp * lp * lp * sin_a * sin_a
    m12 = 0.5 * mp * lr * lp * cos_a
    kinetic = 0.5 * (m11 * theta_dot ** 2 + 2 * m12 * theta_dot * alpha_dot
                     + p.pendulum_inertia_kgm2 * alpha_dot ** 2)
    potential = 0.5 * mp * p.gravity_m_s2 * lp * (1 - cos_a)
    return kinetic + potential
