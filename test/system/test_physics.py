"""The one copy of the physics: its signs, and numpy, torch and batched paths agreeing."""
import numpy as np
import pytest
import torch

from rthcp_core.config import FurutaParams
from rthcp_core.system import physics

P = FurutaParams()


def _random_states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-1.5, -4.0, -10.0, -20.0], [1.5, 4.0, 10.0, 20.0], size=(n, 4))


def test_hanging_at_rest_has_no_acceleration():
    theta_ddot, alpha_ddot = physics.accelerations(0.0, 0.0, 0.0, 0.0, 0.0, P)
    assert theta_ddot == 0.0 and alpha_ddot == 0.0


@pytest.mark.parametrize("alpha", [0.05, 0.5, 1.5])
def test_displaced_pendulum_is_pulled_back_to_hanging(alpha):
    _, alpha_ddot = physics.accelerations(alpha, 0.0, 0.0, 0.0, 0.0, P)
    _, alpha_ddot_mirror = physics.accelerations(-alpha, 0.0, 0.0, 0.0, 0.0, P)
    assert alpha_ddot < 0.0
    assert alpha_ddot_mirror == pytest.approx(-alpha_ddot)


def test_positive_voltage_turns_the_rotor_negative():
    """The paper's sign convention: tau = k_t (-V - k_m theta_dot) / R_m."""
    tau = physics.motor_torque(1.0, 0.0, P)
    theta_ddot, _ = physics.accelerations(0.0, 0.0, 0.0, tau, 0.0, P)
    assert tau < 0.0 and theta_ddot < 0.0


def test_accelerations_numpy_equals_torch():
    states = _random_states(256, seed=1)
    torques = np.random.default_rng(2).uniform(-0.02, 0.02, size=(256, 2))
    acc_np = physics.accelerations(states[:, 1], states[:, 2], states[:, 3],
                                   torques[:, 0], torques[:, 1], P)
    s, t = torch.from_numpy(states), torch.from_numpy(torques)
    acc_torch = physics.accelerations(s[:, 1], s[:, 2], s[:, 3], t[:, 0], t[:, 1], P)
    for a_np, a_torch in zip(acc_np, acc_torch):
        np.testing.assert_allclose(a_torch.numpy(), a_np, rtol=1e-12, atol=1e-12)


def test_mechanical_energy_numpy_equals_torch():
    states = _random_states(64, seed=3)
    e_np = physics.mechanical_energy(states, P)
    e_torch = physics.mechanical_energy(torch.from_numpy(states), P)
    np.testing.assert_allclose(e_torch.numpy(), e_np, rtol=1e-12)
    assert (e_np >= 0).all()


@pytest.mark.parametrize("voltage_shape", ["flat", "column"])
def test_prior_step_batched_equals_per_sample(voltage_shape):
    states = torch.from_numpy(_random_states(32, seed=4))
    voltages = torch.from_numpy(np.random.default_rng(5).uniform(-4.0, 4.0, size=32))
    batch_v = voltages if voltage_shape == "flat" else voltages[:, None]
    batched = physics.prior_step(states, batch_v, P, period_s=0.02, substeps=4)
    assert batched.shape == (32, 4)
    for i in range(32):
        single = physics.prior_step(states[i], voltages[i], P, period_s=0.02, substeps=4)
        torch.testing.assert_close(batched[i], single, rtol=1e-12, atol=1e-12)


def test_prior_step_moves_the_state():
    """Guard against a prior that returns its input: from a swing, angles change."""
    state = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    nxt = physics.prior_step(state, torch.tensor(0.0, dtype=torch.float64), P, 0.02, 2)
    assert nxt[3] < 0.0 and nxt[1] < 1.0


def test_prior_step_on_columns_is_the_row_step_transposed():
    """dim=0 (the planner's [4, n] layout) computes the same RK4 step."""
    gen = torch.Generator().manual_seed(2)
    states = torch.randn(16, 4, generator=gen, dtype=torch.float64)
    volts = 4.0 * torch.rand(16, generator=gen, dtype=torch.float64)
    rows = physics.prior_step(states, volts, P, 0.02, substeps=2)
    columns = physics.prior_step(states.t().contiguous(), volts, P, 0.02, substeps=2, dim=0)
    assert columns.shape == (4, 16)
    torch.testing.assert_close(columns.t(), rows, rtol=1e-12, atol=1e-12)
