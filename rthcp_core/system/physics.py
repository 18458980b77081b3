"""Furuta pendulum equations of motion (paper Sec. IV-A), written once for numpy and torch.

State s = (theta, alpha, theta_dot, alpha_dot): theta the rotor angle (0 = centre), alpha the
pendulum angle (0 = hanging, +-pi = upright). The same functions serve the simulated twin
(numpy, one state) and the analytic prior inside the hybrid model and the planner (torch,
a batch): there is exactly one copy of the physics. The 2x2 mass matrix is inverted in
closed form, so a batch of any size costs a fixed number of element-wise operations.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from rthcp_core.config import FurutaParams


def _ops(x):
    return torch if isinstance(x, torch.Tensor) else np


@dataclass(frozen=True)
class Coefficients:
    """The equations' constants, folded once from FurutaParams.

    For a batch in torch they are 0-dim tensors of the batch's dtype: a Python float in a
    tensor expression is wrapped and cast on every operation, which costs more than the
    arithmetic at these sizes (2.1 vs 0.85 us per multiply on 500 states).
    """

    rotor_inertia: Any      # J_1
    pendulum_inertia: Any   # J_2 (M22)
    sin_sq: Any             # 0.25 m_p L_p^2: M11's sin^2 term, and the theta_dot^2 Coriolis
    coupling: Any           # 0.5 m_p L_r L_p: M12 = coupling cos(alpha), and in N1
    coriolis: Any           # 0.5 m_p L_p^2: N1's theta_dot alpha_dot cos term
    gravity: Any            # 0.5 m_p L_p g
    volt_torque: Any        # -k_t / R_m: torque per volt
    emf_torque: Any         # k_t k_m / R_m: back-EMF torque per rad/s of the rotor

    @staticmethod
    def of(p: FurutaParams) -> "Coefficients":
        mp, lr, lp = p.pendulum_mass_kg, p.rotor_length_m, p.pendulum_length_m
        kt_over_r = p.torque_constant_nm_per_a / p.motor_resistance_ohm
        return Coefficients(p.rotor_inertia_kgm2, p.pendulum_inertia_kgm2, 0.25 * mp * lp * lp,
                            0.5 * mp * lr * lp, 0.5 * mp * lp * lp, 0.5 * mp * lp * p.gravity_m_s2,
                            -kt_over_r, kt_over_r * p.back_emf_v_s_per_rad)


def coefficients(p: FurutaParams | Coefficients, like=None) -> Coefficients:
    """``p`` folded (as it is if already folded); 0-dim tensors of ``like``'s dtype when
    ``like`` is a tensor. Fold once outside loops: the models and the twin do."""
    if isinstance(p, Coefficients):
        return p
    floats = Coefficients.of(p)
    if not isinstance(like, torch.Tensor):
        return floats
    with torch.inference_mode(False):     # usable under autograd too (the model fit)
        return Coefficients(*(torch.tensor(getattr(floats, f.name), dtype=like.dtype)
                              for f in fields(Coefficients)))


def motor_torque(voltage_v, theta_dot, p: FurutaParams | Coefficients):
    """Motor torque on the rotor, tau = k_t (-V - k_m theta_dot) / R_m (the paper's sign, docs/paper.md)."""
    c = coefficients(p, theta_dot)
    return c.volt_torque * voltage_v - c.emf_torque * theta_dot


def accelerations(alpha, theta_dot, alpha_dot, rotor_torque_nm, pendulum_torque_nm,
                  p: FurutaParams | Coefficients):
    """(theta_ddot, alpha_ddot) = M(alpha)^-1 ((tau_r, tau_p) - N - G).

    ``rotor_torque_nm`` already contains the motor; the twin adds friction and cable torques
    to it and ``pendulum_torque_nm`` (pass 0 for the frictionless prior). ``p`` may be the
    folded ``coefficients`` (the prior passes them, once per step).
    """
    xp = _ops(alpha)
    c = coefficients(p, alpha)
    sin_a, cos_a = xp.sin(alpha), xp.cos(alpha)
    m11 = c.rotor_inertia + c.sin_sq * (sin_a * sin_a)
    m12 = c.coupling * cos_a
    # N1 = sin (coriolis theta_dot alpha_dot cos - coupling alpha_dot^2)
    n1 = sin_a * alpha_dot * (c.coriolis * (theta_dot * cos_a) - c.coupling * alpha_dot)
    # -N2 - G2 = sin (sin_sq theta_dot^2 cos - gravity)
    f2 = sin_a * (c.sin_sq * (theta_dot * theta_dot * cos_a) - c.gravity)
    if not (isinstance(pendulum_torque_nm, float) and pendulum_torque_nm == 0.0):
        f2 = f2 + pendulum_torque_nm
    f1 = rotor_torque_nm - n1
    inv_det = 1.0 / (m11 * c.pendulum_inertia - m12 * m12)
    theta_ddot = (c.pendulum_inertia * f1 - m12 * f2) * inv_det
    alpha_ddot = (m11 * f2 - m12 * f1) * inv_det
    return theta_ddot, alpha_ddot


def _axpy(x, y, a: float):
    """x + a y, as one op on tensors (a Python-float factor costs a cast of its own)."""
    return torch.add(x, y, alpha=a) if isinstance(x, torch.Tensor) else x + a * y


def rk4_step(accel, theta, alpha, theta_dot, alpha_dot, h: float):
    """One classical Runge-Kutta step of the mechanics.

    ``accel(theta, alpha, theta_dot, alpha_dot) -> (theta_ddot, alpha_ddot)``. RK4 rather
    than the reference's semi-implicit Euler: with an alpha-dependent mass matrix Euler is
    not symplectic and bleeds a third of a large swing's energy in 5 s even at 500 Hz,
    which would be an integrator artefact posing as physics (in the twin) or as model error
    (in the prior). Works on Python floats, numpy arrays and torch tensors alike.
    """
    def shifted(k, scale):
        return (_axpy(theta, k[0], scale), _axpy(alpha, k[1], scale),
                _axpy(theta_dot, k[2], scale), _axpy(alpha_dot, k[3], scale))

    k1 = (theta_dot, alpha_dot, *accel(theta, alpha, theta_dot, alpha_dot))
    s2 = shifted(k1, 0.5 * h)
    k2 = (s2[2], s2[3], *accel(*s2))
    s3 = shifted(k2, 0.5 * h)
    k3 = (s3[2], s3[3], *accel(*s3))
    s4 = shifted(k3, h)
    k4 = (s4[2], s4[3], *accel(*s4))
    sixth = h / 6.0
    return tuple(_axpy(x, _axpy(_axpy(a, b, 2.0), _axpy(d, c, 2.0), 1.0), sixth)
                 for x, a, b, c, d in zip((theta, alpha, theta_dot, alpha_dot), k1, k2, k3, k4))


def prior_step(state: torch.Tensor, voltage_v: torch.Tensor, p: FurutaParams | Coefficients,
               period_s: float, substeps: int = 1, dim: int = -1) -> torch.Tensor:
    """The analytic prior: the frictionless model, RK4 over one control period.

    ``state`` holds its 4 components along ``dim``: (..., 4) by default, [4, n] with
    ``dim=0`` (the planner's layout: each component contiguous, which lets the compiled
    planner vectorise these element-wise operations). ``voltage_v`` has the state's shape
    without ``dim`` ((..., 1) is accepted for (..., 4)); the next state comes back in the
    state's layout. The voltage is held for the period (zero-order hold, as the motor driver
    does), so its torque is computed once and only the back-EMF term follows theta_dot
    through the stages.
    """
    if dim == -1 and voltage_v.dim() == state.dim():
        voltage_v = voltage_v[..., 0]
    c = coefficients(p, state)
    volt_torque_nm = c.volt_torque * voltage_v

    def accel(theta, alpha, theta_dot, alpha_dot):
        return accelerations(alpha, theta_dot, alpha_dot,
                             volt_torque_nm - c.emf_torque * theta_dot, 0.0, c)

    components = state.unbind(dim)
    h = period_s / substeps
    for _ in range(substeps):
        components = rk4_step(accel, *components, h)
    return torch.stack(components, dim=dim)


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
