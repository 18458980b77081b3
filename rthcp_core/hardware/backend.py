"""What the bridge drives: one small interface over the simulated twin and the serial robot.

``Backend`` is the narrow hardware interface (read a state, write a voltage); the bridge
drives it through ``bridge_logic.BridgeLogic``, which puts every backend behind the one
``SafetyLayer`` and decides each tick's voltage. ``SimBackend`` is the twin behind it; the
robot's microcontroller is ``serial_backend.SerialBackend``. What every backend shares lives
here: the ``Sample`` it returns and the errors that say a device cannot be used.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from rthcp_core.config import RunConfig
from rthcp_core.validation import require_finite


@dataclass(frozen=True)
class Sample:
    """One device tick as the learner sees it (SI units, host conventions)."""
    seq: int                       # device tick number
    device_time_s: float           # the device's clock
    host_time_s: float             # time.monotonic() when the host received it
    stamp_s: float                 # device time on time.monotonic() (serial_backend.DeviceClock)
    angles_rad: np.ndarray         # (theta, alpha), unwrapped
    velocities_rad_s: np.ndarray   # (theta_dot, alpha_dot): task.velocity_estimate's rates
    applied_voltage_v: float       # what the device applied after this measurement
    flags: int = 0                 # protocol.StatusFlag bits (0 for the simulator)

    @property
    def state(self) -> np.ndarray:
        """(theta, alpha, theta_dot, alpha_dot), the project's state convention."""
        return np.concatenate([self.angles_rad, self.velocities_rad_s])


@runtime_checkable
class Backend(Protocol):
    """The bridge's view of a pendulum. ``read`` returns each device tick exactly once."""

    def open(self) -> None: ...

    def read(self, timeout_s: float) -> Sample | None:
        """The next tick's state, or None if none arrived within ``timeout_s``."""

    def write(self, voltage_v: float) -> None:
        """The voltage to hold from now until the next write."""

    def close(self) -> None:
        """Command 0 V, then release the device. Safe to call twice."""

    def reset(self, seed: int | None = None) -> bool:
        """Start a new episode if the backend can (True); False: home the device instead."""

    def diagnostics(self) -> dict[str, Any]: ...


class DeviceError(RuntimeError):
    """The device cannot be used as configured; the message says what to fix."""


class ProtocolVersionError(DeviceError):
    """The firmware speaks another protocol version than this host."""


# --------------------------------------------------------------------------- simulator

class SimBackend:
    """The simulated twin, one ``env.step`` per ``read`` (the bridge's tick thread paces it,
    sleeping until each tick's slot)."""

    def __init__(self, env=None, config: RunConfig | None = None, seed: int | None = 0):
        if env is None:
            from rthcp_core.system.twin import make_env
            env = make_env(config if config is not None else RunConfig())
        self.env = env
        self.period_s = env.task.period_s
        self.max_voltage_v = env.task.max_voltage_v
        self._seed = seed
        self._voltage_v = 0.0
        self._pending: Sample | None = None
        self._seq = 0
        self._open = False
        self.episodes = 0

    def open(self) -> None:
        self._open = True
        self.reset(self._seed)

    def reset(self, seed: int | None = None) -> bool:
        obs, _ = self.env.reset(seed=seed)
        self.episodes += 1
        self._voltage_v = 0.0
        self._pending = self._sample(obs, 0.0)
        return True

    def read(self, timeout_s: float = 0.0) -> Sample | None:
        if not self._open:
            raise DeviceError("SimBackend.read before open()")
        if self._pending is not None:
            sample, self._pending = self._pending, None
            return sample
        obs, _, _, _, info = self.env.step(np.array([self._voltage_v / self.max_voltage_v]))
        return self._sample(obs, float(info["applied_voltage_v"]))

    def write(self, voltage_v: float) -> None:
        require_finite("voltage_v", voltage_v)
        self._voltage_v = float(voltage_v)

    def close(self) -> None:
        self._voltage_v = 0.0
        self._open = False

    def diagnostics(self) -> dict[str, Any]:
        return {"backend": "sim", "seq": self._seq, "episodes": self.episodes}

    def _sample(self, obs, applied_v: float) -> Sample:
        seq = self._seq
        self._seq += 1
        now = time.monotonic()
        return Sample(seq, seq * self.period_s, now, now, np.array(obs[:2], dtype=float),
                      np.array(obs[2:], dtype=float), applied_v, 0)
