"""Backends without hardware: the simulator, the safety glue, clocks, filter, serial errors.

The serial backend against the firmware emulator over a pty is in test_emulator.py.
"""
import math

import numpy as np
import pytest

from rthcp_core.backends import (Backend, DeviceClock, DeviceError, SafeBackend, SerialBackend,
                                 SimBackend)
from rthcp_core.config import SafetyConfig, SerialConfig
from rthcp_core.safety import COMMAND_TIMEOUT, OVER_VOLTAGE, ROTOR_LIMIT, SafetyLayer
from rthcp_core.sensing import VelocityFilter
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


def test_safe_backend_zeroes_the_motor_at_the_rotor_limit_and_after_a_timeout():
    bridge = SafeBackend(SimBackend(seed=0), SafetyLayer(SafetyConfig()))
    bridge.open()
    ticks = []
    for _ in range(200):
        bridge.command(-3.0)                          # push the rotor outwards
        tick = bridge.tick(0.0)
        ticks.append(tick)
        if tick.trip:
            break
    assert ticks[-1].trip == ROTOR_LIMIT and ticks[-1].voltage_v == 0.0
    assert ticks[-2].voltage_v == -3.0
    after = [bridge.tick(0.0) for _ in range(3)]
    assert all(t.voltage_v == 0.0 for t in after)
    assert after[-1].sample.applied_voltage_v == pytest.approx(0.0, abs=1e-3)
    assert bridge.diagnostics()["safety_trips"][ROTOR_LIMIT] == 1

    bridge.reset(seed=0)
    bridge.tick(0.0)
    bridge.command(1.0)
    written = [bridge.tick(0.0) for _ in range(4)]
    assert [t.voltage_v for t in written] == [1.0, 1.0, 0.0, 0.0]
    assert written[2].reason == COMMAND_TIMEOUT


def test_safe_backend_refuses_over_voltage_to_zero():
    bridge = SafeBackend(SimBackend(seed=0))
    bridge.open()
    bridge.tick(0.0)
    assert bridge.command(9.0) == (0.0, OVER_VOLTAGE)
    assert bridge.tick(0.0).voltage_v == 0.0


def test_device_clock_tracks_the_least_delayed_offset_and_drift():
    rng = np.random.default_rng(0)
    clock = DeviceClock(drift_ppm=200.0)
    offset, drift = 100.0, 50e-6                  # device slower than host by 50 ppm
    errors = []
    for k in range(3000):
        device_s = 0.02 * k
        true_host_s = offset + device_s * (1 + drift)
        delay_s = 2e-4 + rng.exponential(3e-4)
        stamp = clock.map(device_s, true_host_s + delay_s)
        errors.append(stamp - true_host_s)
    errors = np.array(errors[500:])
    assert errors.min() >= 0.0                    # never stamped before it happened
    assert np.median(errors) < 5e-4               # ~ the smallest transport delay
    assert clock.map(0.0, 5.0) == 5.0             # device time going back: restart


def test_velocity_filter_uses_the_measured_elapsed_time_over_a_gap():
    filt = VelocityFilter(0.02, cutoff_rad_s=0.0)
    filt.reset([0.0, 0.0])
    assert filt.update([0.02, 0.0]) == pytest.approx([1.0, 0.0])
    assert filt.update([0.06, 0.0], elapsed_s=0.04) == pytest.approx([1.0, 0.0])
    with pytest.raises(ValueError, match="elapsed_s"):
        filt.update([0.0, 0.0], elapsed_s=0.0)
    smooth = VelocityFilter(0.02, cutoff_rad_s=50.0)
    smooth.reset([0.0, 0.0], [1.0, 0.0])
    one = smooth.update([0.02, 0.0])
    two = VelocityFilter(0.02, 50.0)
    two.reset([0.0, 0.0], [1.0, 0.0])
    assert two.update([0.04, 0.0], elapsed_s=0.04) == pytest.approx(one)  # constant rate


def test_serial_backend_open_names_a_missing_port():
    backend = SerialBackend(SerialConfig(port="/nonexistent/ttyACM9"))
    with pytest.raises(DeviceError, match="ttyACM9"):
        backend.open()
    assert backend.phase == "closed"
    backend.close()                               # idempotent after a failed open


def test_serial_backend_refuses_bad_arguments():
    with pytest.raises(InvalidInput, match="max_voltage_v"):
        SerialBackend(max_voltage_v=-1.0)
    with pytest.raises(DeviceError, match="before open"):
        SerialBackend().read(0.0)
    with pytest.raises(InvalidInput, match="voltage_v"):
        SerialBackend().write(math.nan)
