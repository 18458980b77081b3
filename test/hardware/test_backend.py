"""The bridge's backend interface and the simulated twin behind it (SimBackend).

The serial backend is in test_serial_backend.py (scripted ports) and test_emulator.py (the
firmware emulator over a pty); the safety layer in front of every backend
(bridge_logic.BridgeLogic) in test/graph/test_bridge_logic.py.
"""
import math

import pytest

from rthcp_core.hardware.backend import Backend, DeviceError, SimBackend
from rthcp_core.hardware.serial_backend import SerialBackend
from rthcp_core.validation import InvalidInput


def test_both_backends_implement_the_interface():
    assert isinstance(SimBackend(), Backend)
    assert isinstance(SerialBackend(), Backend)


def test_sim_backend_returns_every_tick_once_and_applies_the_written_voltage():
    sim = SimBackend(seed=3)
    sim.open()
    first = sim.read(0.0)
    assert first.seq == 0 and first.device_time_s == 0.0 and first.applied_voltage_v == 0.0
    assert first.state.shape == (4,)
    sim.write(-2.0)                                  # -V drives theta positive
    samples = [sim.read(0.0) for _ in range(10)]
    assert [s.seq for s in samples] == list(range(1, 11))
    assert samples[-1].device_time_s == pytest.approx(10 * 0.02)
    assert samples[-1].applied_voltage_v == pytest.approx(-2.0, abs=1e-3)
    assert samples[-1].angles_rad[0] > first.angles_rad[0] + 0.05
    sim.close()
    with pytest.raises(DeviceError, match="before open"):
        sim.read(0.0)


def test_sim_backend_reset_starts_a_new_episode_at_zero_volts():
    sim = SimBackend(seed=0)
    sim.open()
    sim.read(0.0)
    sim.write(3.0)
    sim.read(0.0)
    assert sim.reset(seed=1) is True
    assert abs(sim.read(0.0).angles_rad[0]) <= 0.1     # the task's reset distribution
    assert sim.read(0.0).applied_voltage_v == 0.0


def test_sim_backend_refuses_non_finite_voltages():
    sim = SimBackend()
    sim.open()
    with pytest.raises(InvalidInput, match="voltage_v"):
        sim.write(math.nan)
