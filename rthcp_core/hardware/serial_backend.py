"""The real pendulum's microcontroller behind the bridge's ``backend.Backend`` interface.

``SerialBackend`` speaks the protocol of docs/protocol.md to the firmware: handshake,
Config push, streaming States mapped to angles and rates (the task's estimator),
sequence-gap accounting, and reconnection with backoff when the port vanishes. Every way out of it
commands 0 V first. ``DeviceClock`` maps each State's device time onto the host's
time.monotonic; the bridge maps that onto ROS time (``graph.bridge_clock.RosClock``).
"""
from __future__ import annotations

import atexit
import os
import select
import threading
import time
import weakref
from collections import Counter, deque
from typing import Any, Callable

import numpy as np

from rthcp_core.config import FurutaParams, SerialConfig, TaskConfig
from rthcp_core.hardware import protocol as proto
from rthcp_core.hardware.backend import DeviceError, ProtocolVersionError, Sample
from rthcp_core.system.sensing import Encoder, rate_estimator
from rthcp_core.validation import InvalidInput

HOST_NAME = "rthcp-host"
HOST_VERSION = (0, 1, 0)


class DeviceClock:
    """Maps device time onto host time: the least-delayed offset seen, allowed to drift.

    offset_k = min(offset_{k-1} + drift_ppm * dt, host_k - device_k): transport delays only
    ever add to host - device, so the minimum tracks the true offset (plus the smallest
    delay) and the drift allowance lets it follow a device crystal slower than the host's.
    """

    def __init__(self, drift_ppm: float = 200.0):
        self.drift = drift_ppm * 1e-6
        self.reset()

    def reset(self) -> None:
        self._offset: float | None = None
        self._last_device_s = 0.0

    def map(self, device_time_s: float, host_time_s: float) -> float:
        observed = host_time_s - device_time_s
        if self._offset is None or device_time_s < self._last_device_s:
            self._offset = observed
        else:
            allowed = self._offset + self.drift * (device_time_s - self._last_device_s)
            self._offset = min(allowed, observed)
        self._last_device_s = device_time_s
        return device_time_s + self._offset


_SERIAL_ERRORS: tuple[type[BaseException], ...] = (OSError,)
try:   # pyserial is a runtime dependency, but the module stays importable without it
    import serial as _serial
    _SERIAL_ERRORS = (_serial.SerialException, OSError)
except ImportError:  # pragma: no cover
    _serial = None

#: every counter SerialBackend.diagnostics() reports (0 until it happens)
COUNTERS = ("states", "commands", "writes_dropped", "seq_gaps", "missed_ticks",
            "outage_missed_ticks", "seq_resets", "duplicate_states", "watchdog_states",
            "outages", "stalls", "stall_recoveries", "reconnect_attempts", "reconnects",
            "device_restarts", "late_hellos", "states_before_handshake",
            "unexpected_messages", "polled_reads")
_RETRANSMIT_S = 0.1       # resend an unanswered Hello/Config this often during a handshake
#: across an outage, how far the device's clock may fall behind the host's (the State's
#: own delay) for the stream to go on; half the device's uptime where that is more, plus
#: the clock's drift allowance (SerialBackend doc)
_SAME_SESSION_TOLERANCE_S = 0.5
_LIVE: "weakref.WeakSet[SerialBackend]" = weakref.WeakSet()


@atexit.register
def _zero_all_at_exit() -> None:
    for backend in list(_LIVE):
        backend.close()


class SerialBackend:
    """The real pendulum's microcontroller on a serial port (docs/protocol.md).

    Phases: "closed" -> "hello" -> "config" -> "streaming". An I/O error (the port vanished)
    moves to "disconnected", from where ``read`` reopens the port with exponential backoff.
    No frame for ``stall_timeout_s`` although nothing is waiting to be read moves to
    "stalled": an outage, but the port stays open, because on a loaded host a silent
    stretch is far more often a process that was not scheduled than a device that died,
    and reopening would discard the frames that are about to arrive. Only silence for
    ``stall_reopen_s`` reopens the port. Either way the outage is counted and its cause kept.
    A firmware of another protocol version or one refusing the Config raises DeviceError:
    those need a person, not a retry. "closed" is final until the next ``open``: a ``read``
    or ``write`` running in another thread when ``close`` lands does not reopen the port.

    Missed ticks are device ticks never delivered: in-stream sequence gaps, and across an
    outage the sequence jump from the last State before it to the first one after it. A
    restart shows as States without CONFIGURED, as sequence or device time going back, or,
    across an outage, as device time that fell behind the host's clock since the last
    State's stamp: a device up for longer since its restart than before it lags by at least
    its old uptime, one that went on ticking only by the new State's delay. The limit is
    0.5 s, or half the old uptime where that is more, so a long-running device forgives a
    host that was not scheduled for a while. A Hello while streaming is no restart: the
    device only ever answers Hello, so it is a late answer to one the host resent just
    before it reopened the port.

    A device that restarted after this backend's first State lost its angle references:
    its encoders count from 0 where the joints were at the restart, so the rotor limit and
    homing would refer to the wrong centre. That needs a person, so it raises DeviceError
    (as ever from ``read``, after commanding 0 V) and the backend refuses to open again;
    ``seq_resets``, ``device_restarts`` and the restarted device's ``seq`` (its ticks since
    boot, all missed) are counted first.
    """

    def __init__(self, config: SerialConfig | None = None, max_voltage_v: float = 4.0,
                 serial_factory: Callable[..., Any] | None = None,
                 velocity_estimate: str = TaskConfig.velocity_estimate,
                 params: FurutaParams | None = None):
        """``velocity_estimate`` and ``params``: the run's ``task.velocity_estimate`` and
        physics, so the rates are formed as in the twin the policy may have learned on."""
        self.config = config if config is not None else SerialConfig()
        if not (isinstance(max_voltage_v, (int, float)) and 0 < max_voltage_v <= 32.767):
            raise InvalidInput(f"max_voltage_v = {max_voltage_v!r}: must be in (0, 32.767] V")
        c = self.config
        self.requested_config = proto.Config(c.counts_per_rev,
                                             proto.volts_to_mv(float(max_voltage_v)),
                                             c.watchdog_ms)
        self._factory = serial_factory
        self._encoders = (Encoder(c.counts_per_rev, c.rotor_sign),
                          Encoder(c.counts_per_rev, c.pendulum_sign))
        # counts -> rad for both joints at once: the same products as Encoder.to_radians
        self._rad_per_count = np.array([e.sign * e.rad_per_count for e in self._encoders])
        self._rates = rate_estimator(velocity_estimate, c.period_s, c.velocity_cutoff_rad_s,
                                     params if params is not None else FurutaParams())
        self._clock = DeviceClock(c.clock_drift_ppm)
        self._parser = proto.StreamParser()
        self._port = None
        self._queue: deque[Sample] = deque()
        self.phase = "closed"
        self.firmware: proto.Hello | None = None
        self._command_seq = 0
        self._fresh = True                    # next State starts a new stream
        self._restart_error = ""              # the device restarted: no more streaming
        self._last_seq: int | None = None     # kept across outages for missed_ticks
        self._last_device_us = 0
        self._last_applied_v = 0.0            # held since the last State (its report)
        self._last_stamp_s = 0.0
        self._last_rx = 0.0
        self._state_due_s: float | None = None   # when the next State should arrive
        self._phase_deadline = 0.0
        self._last_sent = 0.0
        self._next_attempt = 0.0
        self._backoff_s = c.reconnect_backoff_s
        self._outage_started: float | None = None
        self._reopened = False                # the port was reopened during this outage
        self.counters: Counter[str] = Counter()
        self.faults: Counter[str] = Counter()
        self.last_fault: proto.Fault | None = None
        self.last_error = ""
        self.outage_cause = ""                # the error that began the latest outage
        self.outage_s_total = 0.0
        self._io_lock = threading.RLock()     # write() may run in another thread than read()
        self._closes = 0                      # close() calls: a reopen racing one is dropped

    # ---------------------------------------------------------------- lifecycle

    def __enter__(self) -> "SerialBackend":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - nothing may escape a finaliser
            pass

    def open(self) -> None:
        """Connect and handshake, or raise DeviceError saying why (no retry here)."""
        if self.phase != "closed":
            return
        if self._restart_error:               # the encoder references are still lost
            raise DeviceError(self._restart_error)
        _LIVE.add(self)
        try:
            self._connect(time.monotonic())
        except _SERIAL_ERRORS as exc:
            self._release()
            self.phase = "closed"
            raise DeviceError(f"cannot open {self.config.port!r}: {exc}") from exc
        deadline = time.monotonic() + self.config.handshake_timeout_s
        try:
            while self.phase != "streaming":
                now = time.monotonic()
                if self.phase == "closed":     # close() in another thread meanwhile
                    raise DeviceError(f"{self.config.port!r}: closed during open()")
                if now >= deadline or self.phase == "disconnected":
                    error = self.last_error or (
                        f"no answer to the handshake within {self.config.handshake_timeout_s}"
                        " s (wrong port, or not rthcp firmware?)")
                    raise DeviceError(f"{self.config.port!r}: {error}")
                self._pump(min(deadline - now, _RETRANSMIT_S), now)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """0 V, then release the port; idempotent, never raises. Under the I/O lock, so a
        read() or write() in another thread sees the backend either open or closed."""
        with self._io_lock:
            self._closes += 1
            if self.phase == "closed" and self._port is None:
                return
            if self._port is not None:
                try:
                    self._send_command(0)
                    self._port.flush()
                except Exception:  # noqa: BLE001 - best effort on a possibly dead port
                    pass
            self._release()
            self._end_outage(time.monotonic())
            self.phase = "closed"
        _LIVE.discard(self)

    def reset(self, seed: int | None = None) -> bool:
        return False   # a real pendulum cannot teleport: run safety.HomingRoutine

    # ---------------------------------------------------------------- I/O

    def read(self, timeout_s: float) -> Sample | None:
        """The next State as a Sample (FIFO, none skipped), or None after ``timeout_s``."""
        if self.phase == "closed":
            raise DeviceError("SerialBackend.read before open() or after close()")
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        try:
            while True:
                if self.phase == "closed":     # close() in another thread meanwhile
                    raise DeviceError(f"{self.config.port!r}: closed during read()")
                if self._queue:
                    return self._queue.popleft()
                now = time.monotonic()
                if now >= deadline:
                    return None
                self._pump(deadline - now, now)
        except DeviceError:
            self.close()
            raise
        except BaseException:
            self._zero_quietly()
            raise

    def write(self, voltage_v: float) -> None:
        """Send the voltage to hold; dropped (and counted) while the link is down."""
        try:
            mv = proto.volts_to_mv(voltage_v)
        except InvalidInput:
            self._zero_quietly()
            raise
        if self.phase != "streaming" and not (mv == 0 and self.phase == "stalled"):
            self.counters["writes_dropped"] += 1   # the firmware watchdog holds 0 V
            return
        try:
            self._send_command(mv)
            self.counters["commands"] += 1
        except _SERIAL_ERRORS as exc:
            self._outage(exc, time.monotonic())

    @property
    def pending(self) -> int:
        """States received but not yet read."""
        return len(self._queue)

    def diagnostics(self) -> dict[str, Any]:
        now = time.monotonic()
        current = 0.0 if self._outage_started is None else now - self._outage_started
        fw = self.firmware
        return {
            "backend": "serial", "port": self.config.port, "phase": self.phase,
            "connected": self.phase == "streaming",
            "firmware": None if fw is None else
            f"{fw.firmware_name} {'.'.join(map(str, fw.firmware_version))} "
            f"(protocol {fw.protocol_version})",
            "outage_s_current": current, "outage_s_total": self.outage_s_total + current,
            "last_error": self.last_error, "outage_cause": self.outage_cause,
            "last_fault": None if self.last_fault is None else
            f"{_fault_name(self.last_fault.code)}: {self.last_fault.detail}",
            "faults": dict(self.faults), "pending": len(self._queue),
            "parser": self._parser.stats.as_dict(),
            **{name: self.counters[name] for name in COUNTERS}}

    # ---------------------------------------------------------------- internals

    def _send_command(self, voltage_mv: int) -> None:
        """A Command with the next seq; numbered and sent under one lock, so the read and
        write threads never send the same seq or send them out of order."""
        with self._io_lock:
            seq = self._command_seq
            self._command_seq = (seq + 1) & 0xFFFFFFFF
            self._send(proto.Command(seq, voltage_mv))

    def _send(self, msg: proto.Message) -> None:
        with self._io_lock:
            if self._port is None:
                raise ConnectionError("the port was closed meanwhile")  # an OSError
            self._write_port(self._port, proto.encode(msg))

    def _write_port(self, port, data: bytes) -> None:
        """Write all of ``data``; a timeout only after write_timeout_s of actual waiting.

        pyserial's write(), with a write timeout, checks the clock right after os.write has
        taken the bytes: a host descheduled for longer than the timeout just then (it
        happens under load) got SerialTimeoutException for a write that went out, and an
        outage with a reconnect. Its descriptor is non-blocking, so the bytes go with
        os.write and a full output buffer is waited on with select.
        """
        fd = getattr(port, "fd", None)
        if _serial is None or not isinstance(port, _serial.Serial) or not isinstance(fd, int):
            port.write(data)
            return
        view = memoryview(data)
        while view:
            try:
                view = view[os.write(fd, view):]
                continue
            except BlockingIOError:
                pass
            except OSError as exc:
                raise _serial.SerialException(f"write failed: {exc}") from exc
            _, ready, _ = select.select([], [fd], [], self.config.write_timeout_s)
            if not ready:
                raise _serial.SerialTimeoutException(
                    f"write blocked for {self.config.write_timeout_s} s (the device is not "
                    "taking bytes)")

    def _zero_quietly(self) -> None:
        """0 V wherever write() would send it: streaming, or stalled (the port is open)."""
        if self._port is not None and self.phase in ("streaming", "stalled"):
            try:
                self._send_command(0)
            except Exception:  # noqa: BLE001 - the caller's exception matters more
                pass

    def _release(self) -> None:
        with self._io_lock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001
                pass

    def _connect(self, now: float) -> None:
        c = self.config
        factory = self._factory
        if factory is None:
            if _serial is None:   # pragma: no cover
                raise DeviceError("pyserial is not installed")
            factory = _serial.Serial
        closes = self._closes
        port = factory(port=c.port, baudrate=c.baud, timeout=0,
                       write_timeout=c.write_timeout_s)
        with self._io_lock:
            if self._closes != closes:   # close() in another thread meanwhile: stay closed
                try:
                    port.close()
                except Exception:  # noqa: BLE001
                    pass
                return
            self._port = port
            port.reset_input_buffer()
            self._parser.reset()
            self._reopened = self._outage_started is not None
            self.phase = "hello"
            self._phase_deadline = now + c.handshake_timeout_s
            self._last_rx = now
            self._send(proto.Hello(proto.PROTOCOL_VERSION, HOST_NAME, HOST_VERSION))
            self._last_sent = now

    def _outage(self, error: BaseException | str, now: float) -> None:
        with self._io_lock:
            self._outage_locked(error, now)

    def _outage_locked(self, error: BaseException | str, now: float) -> None:
        if self.phase == "closed":    # close() released the port: no outage, no reconnect
            return
        self.last_error = str(error)
        if self._outage_started is None:
            self._outage_started = now
            self.outage_cause = self.last_error
            self.counters["outages"] += 1
        # A vanished port fails the command thread's write and the read loop's select
        # alike: the second report is the same loss, not a failed reconnect attempt.
        already_waiting = self.phase == "disconnected" and now < self._next_attempt
        self._release()
        self.phase = "disconnected"
        self._fresh = True
        if not already_waiting:
            self._next_attempt = now + self._backoff_s
            self._backoff_s = min(2.0 * self._backoff_s, self.config.reconnect_backoff_max_s)

    def _end_outage(self, now: float) -> None:
        if self._outage_started is not None:
            self.outage_s_total += now - self._outage_started
            self._outage_started = None

    def _pump(self, wait_s: float, now: float) -> None:
        """One step of the link: reconnect, retransmit, or read whatever has arrived."""
        c = self.config
        if self.phase == "disconnected":
            if now < self._next_attempt:
                time.sleep(max(0.0, min(wait_s, self._next_attempt - now)))
                return
            self.counters["reconnect_attempts"] += 1
            try:
                self._connect(now)
            except _SERIAL_ERRORS as exc:
                self._outage(exc, now)
            return
        if self.phase in ("hello", "config"):
            if now >= self._phase_deadline:
                self._outage(f"handshake timed out in phase {self.phase!r} after "
                             f"{c.handshake_timeout_s} s", now)
                return
            if now - self._last_sent >= _RETRANSMIT_S:
                try:
                    self._send(proto.Hello(proto.PROTOCOL_VERSION, HOST_NAME, HOST_VERSION)
                               if self.phase == "hello" else self.requested_config)
                except _SERIAL_ERRORS as exc:
                    self._outage(exc, now)
                    return
                self._last_sent = now
            wait_s = min(wait_s, _RETRANSMIT_S, max(0.0, self._phase_deadline - now))
        port = self._port     # write() or close() in another thread may drop it
        if port is None:      # ... and a phase change here may have overwritten its outage
            with self._io_lock:
                if self._port is None and self.phase not in ("disconnected", "closed"):
                    self._outage_locked("the port was closed meanwhile", now)
            return
        polling = False
        if self.phase in ("streaming", "stalled"):
            # wake up in time to notice silence, but judge it only after a read found nothing
            limit_s = c.stall_timeout_s if self.phase == "streaming" else c.stall_reopen_s
            wait_s = min(wait_s, max(0.0, self._last_rx + limit_s - now))
            due_s = self._state_due_s
            if c.spin_before_state_s and self.phase == "streaming" and due_s is not None:
                # a CPU that slept in select must first wake up (a halted virtual CPU takes
                # long); within spin_before_state_s of the State's due time the thread
                # polls instead, and blocks again if the State is that late
                if now < due_s - c.spin_before_state_s:
                    wait_s = min(wait_s, due_s - c.spin_before_state_s - now)
                elif now < due_s + c.spin_before_state_s:
                    wait_s, polling = 0.0, True
        try:
            fd = port.fileno()
            ready, _, _ = select.select([fd], [], [], max(0.0, wait_s))
            data = self._read_ready(port, fd) if ready else b""
        except _SERIAL_ERRORS as exc:
            self._outage(exc, time.monotonic())
            return
        rx_s = time.monotonic()
        if data:
            self.counters["polled_reads"] += polling
            before = self._parser.stats.frames
            try:
                with self._io_lock:   # no close() between the phase checks and the changes
                    if self.phase == "closed":
                        return
                    for msg in self._parser.feed(data):
                        self._handle(msg, rx_s)    # may answer (Config, Hello) on the port
            except _SERIAL_ERRORS as exc:
                self._outage(exc, time.monotonic())
                return
            if self._parser.stats.frames > before:
                self._last_rx = rx_s
                return
        if self.phase == "streaming" and rx_s - self._last_rx > c.stall_timeout_s:
            self._stall(rx_s)
        elif self.phase == "stalled" and rx_s - self._last_rx > c.stall_reopen_s:
            self._outage(f"no valid frame for {c.stall_reopen_s} s (device stalled); "
                         "reopening the port", rx_s)

    @staticmethod
    def _read_ready(port, fd: int) -> bytes:
        """What a readable port holds. A pyserial port is read with one os.read of its
        descriptor: its own read(n) with timeout 0 polls again around the read (two more
        syscalls and a Timeout object per State, on the hot path)."""
        if _serial is not None and isinstance(port, _serial.Serial) and \
                getattr(port, "fd", None) == fd:
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                return b""
            except OSError as exc:
                raise _serial.SerialException(f"read failed: {exc}") from exc
            if not data:   # what pyserial reports for a vanished USB device
                raise _serial.SerialException(
                    "device reports readiness to read but returned no data "
                    "(device disconnected or multiple access on port?)")
            return data
        return port.read(4096)

    def _stall(self, now: float) -> None:
        """Silence with nothing pending: an outage, but the port stays open (class doc)."""
        with self._io_lock:
            if self.phase != "streaming":    # write() in another thread saw an I/O error
                return
            self.counters["stalls"] += 1
            self.last_error = f"no valid frame for {self.config.stall_timeout_s} s (device stalled)"
            if self._outage_started is None:
                self._outage_started = now
                self.outage_cause = self.last_error
                self.counters["outages"] += 1
            self.phase = "stalled"
            self._fresh = True

    def _handle(self, msg: proto.Message, rx_s: float) -> None:
        if isinstance(msg, proto.State):
            if self.phase in ("streaming", "stalled"):
                self._on_state(msg, rx_s)
            else:
                self.counters["states_before_handshake"] += 1
        elif isinstance(msg, proto.Hello):
            self._on_hello(msg, rx_s)
        elif isinstance(msg, proto.Config):
            self._on_config(msg, rx_s)
        elif isinstance(msg, proto.Fault):
            self._on_fault(msg)
        else:
            self.counters["unexpected_messages"] += 1

    def _on_hello(self, hello: proto.Hello, now: float) -> None:
        self.firmware = hello
        if hello.protocol_version != proto.PROTOCOL_VERSION:
            raise ProtocolVersionError(
                f"{self.config.port!r}: firmware {hello.firmware_name!r} "
                f"{'.'.join(map(str, hello.firmware_version))} speaks protocol version "
                f"{hello.protocol_version}, this host speaks {proto.PROTOCOL_VERSION}; "
                "flash the matching firmware or install the matching rthcp")
        if self.phase in ("streaming", "stalled"):   # a late answer (class doc)
            self.counters["late_hellos"] += 1
            return
        self.phase = "config"
        self._phase_deadline = now + self.config.handshake_timeout_s
        self._send(self.requested_config)
        self._last_sent = now

    def _on_config(self, applied: proto.Config, now: float) -> None:
        if self.phase != "config":
            return
        if applied != self.requested_config:
            raise DeviceError(f"{self.config.port!r}: firmware applied {applied}, "
                              f"not the requested {self.requested_config}")
        self.phase = "streaming"
        self._backoff_s = self.config.reconnect_backoff_s
        self._last_rx = now
        if self._outage_started is not None:
            self.counters["reconnects" if self._reopened else "stall_recoveries"] += 1
        self._reopened = False
        self._end_outage(now)

    def _on_fault(self, fault: proto.Fault) -> None:
        self.last_fault = fault
        self.faults[_fault_name(fault.code)] += 1
        if self.phase == "config" and fault.code == proto.FaultCode.BAD_CONFIG:
            raise DeviceError(f"{self.config.port!r}: firmware refused "
                              f"{self.requested_config}: {fault.detail}")
        if fault.code == proto.FaultCode.VERSION_MISMATCH:
            raise ProtocolVersionError(f"{self.config.port!r}: firmware reports a protocol "
                                       f"version mismatch: {fault.detail}")

    def _device_restarted(self, state: proto.State, why: str) -> None:
        """A restart after the first State: count it, then raise DeviceError (class doc)."""
        counters = self.counters
        counters["device_restarts"] += 1
        counters["seq_resets"] += 1
        counters["missed_ticks"] += state.seq      # its ticks since boot, none delivered
        if self._fresh:
            counters["outage_missed_ticks"] += state.seq
        self._restart_error = (
            f"{self.config.port!r}: the device restarted ({why}, seq {self._last_seq} -> "
            f"{state.seq}); its encoder counts now start from where the joints were at the "
            "restart, so every angle, the rotor limit and homing would refer to the wrong "
            "centre. The motor was left at 0 V. Centre the rotor, let the pendulum hang "
            "still, and restart the bridge")
        self.last_error = self._restart_error
        raise DeviceError(self._restart_error)

    def _classify(self, state: proto.State, rx_s: float) -> tuple[int, str] | None:
        """(ticks lost since the previous delivered State, why the device restarted: "" if
        it did not), or None for a duplicate. Called once a State was delivered. The session
        continues when seq and device time both moved forward and, across an outage,
        device time moved on as far as host time did (class doc)."""
        gap = (state.seq - self._last_seq) & 0xFFFFFFFF
        if gap == 0 and state.device_time_us == self._last_device_us:
            return None
        if not (0 < gap <= 0x7FFFFFFF and state.device_time_us > self._last_device_us):
            return state.seq, "its tick count or clock went back"
        if self._fresh:
            host_s = rx_s - self._last_stamp_s
            lag_s = host_s - (state.device_time_us - self._last_device_us) * 1e-6
            if lag_s > max(_SAME_SESSION_TOLERANCE_S, 0.5e-6 * self._last_device_us) \
                    + self._clock.drift * host_s:
                return state.seq, f"its clock fell {lag_s:.1f} s behind the host's across " \
                    "the outage"
        return gap - 1, ""

    def _on_state(self, state: proto.State, rx_s: float) -> None:
        first = self._last_seq is None            # the first State ever: nothing before it
        if not state.flags & proto.StatusFlag.CONFIGURED:
            self.counters["states_before_handshake"] += 1
            if not first:
                self._device_restarted(state, "it lost its Config")
            # lost right after the handshake, before any State: configure it again
            self.counters["device_restarts"] += 1
            self.phase = "hello"
            self._phase_deadline = rx_s + self.config.handshake_timeout_s
            self._send(proto.Hello(proto.PROTOCOL_VERSION, HOST_NAME, HOST_VERSION))
            self._last_sent = rx_s
            return
        lost = 0
        if not first:
            verdict = self._classify(state, rx_s)
            if verdict is None:
                self.counters["duplicate_states"] += 1
                return
            lost, why = verdict
            if why:
                self._device_restarted(state, why)
        counters = self.counters
        counters["states"] += 1
        if not first:
            if self._fresh:                       # across an outage
                counters["outage_missed_ticks"] += lost
            elif lost:
                counters["seq_gaps"] += 1
            counters["missed_ticks"] += lost
        if self.phase == "stalled":               # the device spoke again: outage over
            self.phase = "streaming"
            counters["stall_recoveries"] += 1
            self._end_outage(rx_s)
        device_s = state.device_time_us * 1e-6
        angles = np.array((state.rotor_counts, state.pendulum_counts), dtype=float)
        angles *= self._rad_per_count
        if first:
            self._clock.reset()                   # a new device clock
        if first or self._fresh:
            self._fresh = False
            self._rates.reset(angles)
            velocities = np.zeros(2)
        else:
            elapsed_s = (state.device_time_us - self._last_device_us) * 1e-6
            # a State reports the voltage from its measurement on: the last one's was held
            velocities = self._rates.update(angles, elapsed_s if lost else None,
                                            voltage_v=self._last_applied_v)
        applied_v = proto.mv_to_volts(state.applied_voltage_mv)
        self._last_seq = state.seq
        self._last_device_us = state.device_time_us
        self._last_applied_v = applied_v
        if state.flags & proto.StatusFlag.WATCHDOG:
            counters["watchdog_states"] += 1
        stamp_s = self._last_stamp_s = self._clock.map(device_s, rx_s)
        # the least-delayed arrival one device period on (the clock tracks the fastest path)
        self._state_due_s = stamp_s + self.config.period_s
        self._queue.append(Sample(state.seq, device_s, rx_s, stamp_s, angles, velocities,
                                  applied_v, state.flags))


def _fault_name(code: int) -> str:
    try:
        return proto.FaultCode(code).name.lower()
    except ValueError:
        return f"code_{code}"
