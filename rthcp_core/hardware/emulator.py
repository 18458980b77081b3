"""A firmware emulator: the pendulum's microcontroller, on a pseudo-terminal, driving the twin.

It behaves as docs/protocol.md says the firmware must: it streams a State every tick of its
own 50 Hz clock, answers Hello and Config, applies Commands (clamped to the configured
maximum) and zeroes the motor when commands stop for watchdog_ms. It can also misbehave
on request (``FaultInjection``): corrupt or drop frames, add garbage or delay, stop
responding, or vanish like an unplugged USB device. Hosts open a stable symlink
(``emulator.port``) that is re-pointed to a fresh pty after each simulated replug.

    rthcp firmware-emulator --pty            # prints the path to open
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import random
import select
import shutil
import sys
import tempfile
import threading
import time
import tty
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from rthcp_core.hardware import protocol as proto
from rthcp_core.system.sensing import Encoder
from rthcp_core.validation import InvalidInput

FIRMWARE_NAME = "rthcp-emulator"
FIRMWARE_VERSION = (0, 1, 0)
HARDWARE_MAX_MV = 10000         # what the emulated amplifier can drive at most
_TX_BUFFER_MAX = 4096           # bytes queued for a slow or absent host before dropping


@dataclass
class FaultInjection:
    """Misbehaviour on request; every probability is per frame (per tick for garbage)."""
    corrupt_probability: float = 0.0   # flip one byte of an outgoing frame
    drop_probability: float = 0.0      # do not send a State (the host sees a sequence gap)
    garbage_probability: float = 0.0   # send a burst of random bytes before the State
    garbage_bytes: int = 16
    delay_s: float = 0.0               # hold every outgoing frame this long (a slow line, FIFO)
    disconnect_every_s: float = 0.0    # unplug periodically (0: never) ...
    disconnect_for_s: float = 0.5      # ... for this long
    stall_every_s: float = 0.0         # stop responding periodically (0: never) ...
    stall_for_s: float = 0.5           # ... for this long

    def __post_init__(self) -> None:
        for name in ("corrupt_probability", "drop_probability", "garbage_probability"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise InvalidInput(f"FaultInjection.{name} = {value!r}: must lie in [0, 1]")
        for name in ("delay_s", "disconnect_every_s", "disconnect_for_s", "stall_every_s",
                     "stall_for_s", "garbage_bytes"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise InvalidInput(f"FaultInjection.{name} = {value!r}: must be >= 0")


class FirmwareEmulator:
    """The firmware's main loop over a pty; ``start()`` runs it in a thread until ``stop()``.

    Methods called from other threads (``disconnect``, ``stall``, ``inject_garbage``) are
    queued and carried out by the loop thread.
    """

    def __init__(self, env=None, *, period_s: float | None = None, link_path: str | None = None,
                 protocol_version: int = proto.PROTOCOL_VERSION,
                 firmware_name: str = FIRMWARE_NAME,
                 firmware_version: tuple[int, int, int] = FIRMWARE_VERSION,
                 faults: FaultInjection | None = None, seed: int = 0,
                 encoder_signs: tuple[int, int] = (1, 1), drift_ppm: float = 0.0,
                 initial_state=None, record_send_times: bool = False,
                 log: Callable[[str], None] | None = None):
        if env is None:
            from rthcp_core.system.twin import FurutaTwinEnv
            env = FurutaTwinEnv()
        self.env = env
        self.period_s = float(period_s if period_s is not None else env.task.period_s)
        if not self.period_s > 0:
            raise InvalidInput(f"period_s = {period_s!r}: must be > 0")
        self.hello = proto.Hello(protocol_version, firmware_name, firmware_version)
        self.faults = faults if faults is not None else FaultInjection()
        self.encoder_signs = encoder_signs
        self._encoders = [Encoder(2048, sign) for sign in encoder_signs]
        # joint angles where the encoders read 0: a real board's counters start at 0 at
        # power-on, so a reboot moves this to wherever the joints are then
        self._encoder_zero_rad = np.zeros(2)
        self.drift = drift_ppm * 1e-6
        self._rng = random.Random(seed)
        self._seed = seed
        self._initial_state = initial_state
        self._log = log or (lambda line: None)
        self._own_dir: str | None = None
        if link_path is None:
            self._own_dir = tempfile.mkdtemp(prefix="rthcp-fw-")
            link_path = os.path.join(self._own_dir, "tty")
        self.port = str(link_path)
        self.slave_path: str | None = None
        self.stats: Counter[str] = Counter()
        self.send_times: dict[int, float] | None = {} if record_send_times else None
        #: with record_send_times, every State made (sent or not), by seq (tests, benchmarks)
        self.state_log: dict[int, proto.State] | None = {} if record_send_times else None
        self._requests: deque[Callable[[float], None]] = deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._reset_firmware()
        self._master: int | None = None
        self._slave: int | None = None
        # set again by run(); defined here so the firmware logic can be driven without it
        self._obs = np.zeros(4)
        self._t0 = 0.0
        self._next_tick_s = 0.0              # the tick timer: the next State is due then
        self._step_at = math.inf

    # ---------------------------------------------------------------- public API

    def start(self) -> "FirmwareEmulator":
        """Run the loop in a daemon thread; returns once the pty exists."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="firmware-emulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(5.0):
            raise RuntimeError("firmware emulator did not start within 5 s")
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> "FirmwareEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def disconnect(self, duration_s: float, reboot: bool = False) -> None:
        """Vanish like an unplugged USB device; reappear (new pty) after ``duration_s``.

        ``reboot``: come back as a board powered by the USB cable does, restarted (tick
        numbers, clock and encoder counts from 0, no Config); otherwise it kept running on
        its own supply.
        """
        self._requests.append(lambda now: self._unplug(now, duration_s, reboot))

    def reboot(self) -> None:
        """Restart the firmware with the port kept open (a reset behind a USB-serial chip):
        as after ``disconnect(reboot=True)``, the encoders count from where the joints are."""
        self._requests.append(self._reboot)

    def stall(self, duration_s: float) -> None:
        """Stop responding (no frames out, input discarded) for ``duration_s``."""
        self._requests.append(lambda now: setattr(self, "_stalled_until", now + duration_s))

    def inject_garbage(self, n_bytes: int) -> None:
        self._requests.append(lambda now: self._send_raw(
            bytes(self._rng.getrandbits(8) for _ in range(n_bytes)), counted="garbage_bytes"))

    @property
    def watchdog_tripped(self) -> bool:
        return self._watchdog_tripped

    @property
    def configured(self) -> bool:
        return self._config is not None

    @property
    def output_voltage_v(self) -> float:
        """The voltage the emulated amplifier drives right now."""
        return self._output_mv / 1000.0

    # ---------------------------------------------------------------- the loop

    def run(self, stop_event: threading.Event | None = None) -> None:
        """The firmware main loop (blocking) until ``stop_event`` (or ``stop()``) is set.

        The physics step of a tick runs half a period after its State was sent: a real
        firmware's pendulum moves on its own, and here the step would otherwise take the
        CPU at the moment the host needs it to receive that State.
        """
        stop = stop_event if stop_event is not None else self._stop
        obs, _ = self.env.reset(seed=self._seed, options=None if self._initial_state is None
                                else {"state": self._initial_state})
        self._obs = np.asarray(obs, dtype=float)
        self._t0 = time.monotonic()
        f = self.faults
        self._next_disconnect = (self._t0 + f.disconnect_every_s if f.disconnect_every_s
                                 else math.inf)
        self._next_stall = self._t0 + f.stall_every_s if f.stall_every_s else math.inf
        self._open_pty()
        self._ready.set()
        self._next_tick_s = self._t0
        period = self.period_s / (1.0 + self.drift)
        self._step_at = math.inf
        try:
            while not stop.is_set():
                now = time.monotonic()
                while self._requests:
                    self._requests.popleft()(now)
                self._scheduled_faults(now)
                if self._master is None and now >= self._reopen_at:
                    if self._reboot_on_replug:
                        self._reboot(now)
                    self._open_pty()
                self._flush(now)
                if now >= self._step_at:
                    self._step_physics()
                    continue
                if now >= self._next_tick_s:
                    self._tick(now, self._next_tick_s)
                    self._next_tick_s += period
                    if now - self._next_tick_s > 5 * period:   # the OS starved us: restart
                        self.stats["overruns"] += 1
                        self._next_tick_s = now + period
                    continue
                wait = min(self._next_tick_s, self._step_at) - now
                if self._delayed:
                    wait = min(wait, self._delayed[0][0] - now)
                if self._master is None:
                    time.sleep(max(0.0, min(wait, self._reopen_at - now)))
                    continue
                wlist = [self._master] if self._tx else []
                readable, _, _ = select.select([self._master], wlist, [], max(0.0, wait))
                if readable:
                    self._receive(time.monotonic())
        finally:
            self._close_pty()
            if self._own_dir is not None:
                shutil.rmtree(self._own_dir, ignore_errors=True)
            self._ready.set()

    # ---------------------------------------------------------------- firmware logic

    def _reset_firmware(self) -> None:
        self._config: proto.Config | None = None
        self._host_version_ok = False
        self._version_mismatch = False   # the latest Hello since power-on spoke another version
        self._command_mv = 0
        self._output_mv = 0
        self._clamped = False
        self._last_command_s: float | None = None
        self._watchdog_tripped = False
        self._fault_flag = False
        self._not_configured_reported = False
        self._seq = 0
        self._tx = bytearray()
        self._delayed: deque[tuple[float, int | None, bytes]] = deque()   # (due, seq, bytes)
        self._stalled_until = 0.0
        self._reopen_at = math.inf
        self._reboot_on_replug = False

    def _tick(self, now: float, slot_s: float | None = None) -> None:
        """One device tick, due at ``slot_s`` (default ``now``) and run at ``now``. The State
        carries the slot's time, as a hardware timer's tick would: a late thread delays the
        bytes, not the clock."""
        slot_s = now if slot_s is None else slot_s
        if self._step_at != math.inf:      # the OS starved us of the half period
            self._step_physics()
        cfg = self._config
        if cfg is not None and self._last_command_s is not None and \
                (now - self._last_command_s) * 1000.0 > cfg.watchdog_ms:
            if not self._watchdog_tripped:
                self._watchdog_tripped = True
                self.stats["watchdog_trips"] += 1
                self._fault(proto.FaultCode.WATCHDOG, f"no command for {cfg.watchdog_ms} ms")
            self._command_mv = 0
        self._output_mv = self._command_mv if cfg is not None else 0
        flags = 0
        if cfg is not None:
            flags |= proto.StatusFlag.CONFIGURED
        if self._watchdog_tripped:
            flags |= proto.StatusFlag.WATCHDOG
        if self._clamped:
            flags |= proto.StatusFlag.CLAMPED
        if self._fault_flag:
            flags |= proto.StatusFlag.FAULT
            self._fault_flag = False
        if self._version_mismatch:
            flags |= proto.StatusFlag.VERSION_MISMATCH
        counts_per_rev = cfg.counts_per_rev if cfg is not None else 2048
        if self._encoders[0].counts_per_rev != counts_per_rev:
            self._encoders = [Encoder(counts_per_rev, sign) for sign in self.encoder_signs]
        counts = [_wrap_i32(int(encoder.to_counts(angle)))
                  for angle, encoder in zip(self._obs[:2] - self._encoder_zero_rad,
                                            self._encoders)]
        device_us = int((slot_s - self._t0) * (1.0 + self.drift) * 1e6)
        state = proto.State(self._seq & 0xFFFFFFFF, device_us, counts[0], counts[1],
                            self._output_mv, flags)
        if self.state_log is not None:
            self.state_log[state.seq] = state
        self._send_state(state, now)
        self._seq += 1
        self.stats["ticks"] += 1
        self._step_voltage_mv = self._output_mv
        self._step_at = now + 0.5 * self.period_s

    def _step_physics(self) -> None:
        """The pendulum's motion over the tick, under the voltage chosen at its start."""
        self._step_at = math.inf
        action = self._step_voltage_mv / 1000.0 / self.env.task.max_voltage_v
        obs, *_ = self.env.step(np.array([action]))
        self._obs = np.asarray(obs, dtype=float)

    def _handle(self, msg: proto.Message, now: float) -> None:
        if isinstance(msg, proto.Command):
            self.stats["commands"] += 1
            if self._config is None:
                if not self._not_configured_reported:
                    self._not_configured_reported = True
                    self._fault(proto.FaultCode.NOT_CONFIGURED, "Command before Config")
                return
            limit = self._config.max_voltage_mv
            self._clamped = abs(msg.voltage_mv) > limit
            self._command_mv = max(-limit, min(limit, msg.voltage_mv))
            self._last_command_s = now
            self._watchdog_tripped = False
        elif isinstance(msg, proto.Hello):
            self.stats["hellos"] += 1
            self._send(self.hello)
            self._host_version_ok = msg.protocol_version == self.hello.protocol_version
            self._version_mismatch = not self._host_version_ok
            if not self._host_version_ok:
                self.stats["hello_mismatch"] += 1
                self._config = None        # a host of another version must not drive the motor
                self._forget_command()
                self._fault(proto.FaultCode.VERSION_MISMATCH,
                            f"host v{msg.protocol_version}, firmware "
                            f"v{self.hello.protocol_version}")
        elif isinstance(msg, proto.Config):
            self.stats["configs"] += 1
            if not self._host_version_ok:
                self._fault(proto.FaultCode.VERSION_MISMATCH, "Config before a matching Hello")
                return
            # any Config, refused or not, starts from 0 V: the watchdog arms only with the
            # next Command, so the previous one would otherwise drive the motor unguarded
            self._forget_command()
            problem = _config_problem(msg)
            if problem:
                self._config = None
                self._fault(proto.FaultCode.BAD_CONFIG, problem)
                return
            self._config = msg
            self._not_configured_reported = False
            self._send(msg)
        else:
            self.stats["unexpected_messages"] += 1

    def _forget_command(self) -> None:
        """No Command in force: 0 V, the watchdog unarmed, no CLAMPED or WATCHDOG flag (the
        C firmware's device_forget_command)."""
        self._command_mv = 0
        self._clamped = False
        self._last_command_s = None
        self._watchdog_tripped = False

    def _fault(self, code: int, detail: str) -> None:
        self._fault_flag = True
        self.stats["faults_raised"] += 1
        self._send(proto.Fault(code, detail[:proto.MAX_DETAIL]))

    # ---------------------------------------------------------------- faults and I/O

    def _scheduled_faults(self, now: float) -> None:
        f = self.faults
        if now >= self._next_disconnect:
            self._next_disconnect = now + f.disconnect_every_s
            self._unplug(now, f.disconnect_for_s)
        if now >= self._next_stall:
            self._next_stall = now + f.stall_every_s
            self._stalled_until = now + f.stall_for_s

    def _stalled(self, now: float) -> bool:
        return now < self._stalled_until

    def _send_state(self, state: proto.State, now: float) -> None:
        f = self.faults
        if self._master is None or self._stalled(now):
            self.stats["states_unsent"] += 1
            return
        if f.garbage_probability and self._rng.random() < f.garbage_probability:
            self._send_raw(bytes(self._rng.getrandbits(8) for _ in range(int(f.garbage_bytes))),
                           counted="garbage_bytes")
        if f.drop_probability and self._rng.random() < f.drop_probability:
            self.stats["states_dropped"] += 1
            return
        frame = proto.encode(state)
        if f.corrupt_probability and self._rng.random() < f.corrupt_probability:
            frame = self._corrupt(frame)
        self._send_raw(frame, seq=state.seq)

    def _corrupt(self, frame: bytes) -> bytes:
        data = bytearray(frame)
        data[self._rng.randrange(len(data))] ^= self._rng.randrange(1, 256)
        self.stats["frames_corrupted"] += 1
        return bytes(data)

    def _send(self, msg: proto.Message) -> None:
        if self._master is None or self._stalled(time.monotonic()):
            return
        frame = proto.encode(msg)
        if self.faults.corrupt_probability and \
                self._rng.random() < self.faults.corrupt_probability:
            frame = self._corrupt(frame)
        self._send_raw(frame)

    def _send_raw(self, data: bytes, seq: int | None = None, counted: str = "") -> None:
        """Every outgoing byte passes here; with ``delay_s`` it waits in one FIFO queue,
        so frames arrive in the order they were made, as on a serial line."""
        if self._master is None:
            return
        if counted:
            self.stats[counted] += len(data)
        if self.faults.delay_s > 0 or self._delayed:   # behind what is already delayed
            self._delayed.append((time.monotonic() + self.faults.delay_s, seq, data))
            return
        self._transmit(data, seq)

    def _transmit(self, data: bytes, seq: int | None) -> None:
        if len(self._tx) + len(data) > _TX_BUFFER_MAX:   # nobody reads: drop, as a UART would
            self.stats["tx_overflow_bytes"] += len(self._tx) + len(data)
            self._tx.clear()
            return
        if seq is not None:
            self.stats["states_sent"] += 1
            if self.send_times is not None:   # stamped before the write: the host may win
                self.send_times[seq] = time.monotonic()
        self._tx += data
        self._write_out()

    def _write_out(self) -> None:
        try:
            while self._tx:
                n = os.write(self._master, self._tx)
                del self._tx[:n]
        except BlockingIOError:
            pass
        except OSError as exc:
            self.stats["write_errors"] += 1
            self._log(f"write failed: {exc}")
            self._tx.clear()

    def _flush(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, seq, frame = self._delayed.popleft()
            if self._master is not None and not self._stalled(now):
                self._transmit(frame, seq)
        if self._tx and self._master is not None:
            self._write_out()

    def _receive(self, now: float) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                self._log(f"read failed: {exc}")
            return
        if self._stalled(now):
            self.stats["bytes_ignored"] += len(data)
            return
        for msg in self._parser.feed(data):
            self._handle(msg, now)

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)            # binary: no echo, no CR/LF translation
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_path = os.ttyname(slave)
        self._parser = proto.StreamParser()
        self._tx.clear()
        self._reopen_at = math.inf
        tmp = f"{self.port}.{os.getpid()}.tmp"
        if os.path.lexists(tmp):
            os.remove(tmp)
        os.symlink(self.slave_path, tmp)
        os.replace(tmp, self.port)   # atomic: a host never sees a half-made link
        self.stats["pty_opens"] += 1
        self._log(f"firmware emulator: {self.port} -> {self.slave_path}")

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._tx.clear()
        self._delayed.clear()
        try:
            os.remove(self.port)
        except FileNotFoundError:
            pass

    def _unplug(self, now: float, duration_s: float, reboot: bool = False) -> None:
        if self._master is None:
            return
        self.stats["disconnects"] += 1
        self._log(f"firmware emulator: unplugged for {duration_s} s")
        self._close_pty()
        self._reopen_at = now + duration_s
        self._reboot_on_replug = reboot

    def _reboot(self, now: float) -> None:
        """Power-on state: no Config, seq and device clock from 0, and encoder counts from 0
        where the joints are now (the pendulum stays put, its angle references move)."""
        reopen_at, step_at = self._reopen_at, self._step_at
        tx, delayed = self._tx, self._delayed        # bytes already on their way
        self._reset_firmware()
        self._tx, self._delayed = tx, delayed
        self._reopen_at, self._step_at = reopen_at, step_at
        self._t0 = now
        self._next_tick_s = now                       # the tick timer restarts with the clock
        self._encoder_zero_rad = np.array(self._obs[:2], dtype=float)
        self.stats["reboots"] += 1
        self._log("firmware emulator: rebooted")


def _wrap_i32(value: int) -> int:
    """Encoder counters wrap like the firmware's 32-bit registers."""
    return ((value + 2 ** 31) % 2 ** 32) - 2 ** 31


def _config_problem(config: proto.Config) -> str:
    if config.counts_per_rev < 1:
        return f"counts_per_rev={config.counts_per_rev} must be >= 1"
    if not 0 < config.max_voltage_mv <= HARDWARE_MAX_MV:
        return f"max_voltage_mv={config.max_voltage_mv} not in (0, {HARDWARE_MAX_MV}]"
    if not 10 <= config.watchdog_ms <= 10000:
        return f"watchdog_ms={config.watchdog_ms} not in [10, 10000]"
    return ""


# --------------------------------------------------------------------------- CLI

def add_emulator_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``rthcp firmware-emulator``."""
    parser.add_argument("--pty", action="store_true",
                        help="serve on a pseudo-terminal (the only transport) and print its path")
    parser.add_argument("--link", default=None,
                        help="stable path to create for the pty (default: a temp dir)")
    parser.add_argument("--config", default=None, help="run YAML: task, physics, twin")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--protocol-version", type=int, default=proto.PROTOCOL_VERSION,
                        help="pretend to speak this protocol version (to test refusal)")
    parser.add_argument("--corrupt-prob", type=float, default=0.0)
    parser.add_argument("--drop-prob", type=float, default=0.0)
    parser.add_argument("--garbage-prob", type=float, default=0.0)
    parser.add_argument("--delay-ms", type=float, default=0.0)
    parser.add_argument("--disconnect-every-s", type=float, default=0.0)
    parser.add_argument("--disconnect-for-s", type=float, default=0.5)
    parser.add_argument("--stall-every-s", type=float, default=0.0)
    parser.add_argument("--stall-for-s", type=float, default=0.5)
    parser.add_argument("--duration-s", type=float, default=0.0, help="0: until Ctrl-C")
    parser.add_argument("--send-log", default=None,
                        help="write 'seq send_time_monotonic_s' lines here on exit "
                             "(latency benchmarks)")


def run_emulator(args: argparse.Namespace) -> int:
    if not args.pty:
        print("rthcp firmware-emulator: only --pty is supported; pass --pty", file=sys.stderr)
        return 2
    from rthcp_core.config import load_config
    from rthcp_core.system.twin import make_env
    faults = FaultInjection(args.corrupt_prob, args.drop_prob, args.garbage_prob, 16,
                            args.delay_ms / 1000.0, args.disconnect_every_s,
                            args.disconnect_for_s, args.stall_every_s, args.stall_for_s)
    emulator = FirmwareEmulator(make_env(load_config(args.config)), link_path=args.link,
                                protocol_version=args.protocol_version, faults=faults,
                                seed=args.seed, record_send_times=bool(args.send_log),
                                log=lambda line: print(line, flush=True))
    print(f"firmware emulator: protocol v{args.protocol_version}, "
          f"{1.0 / emulator.period_s:.0f} Hz; open {emulator.port} (Ctrl-C to stop)",
          flush=True)
    stop = threading.Event()
    timer = threading.Timer(args.duration_s, stop.set)
    timer.daemon = True
    if args.duration_s > 0:
        timer.start()
    try:
        emulator.run(stop)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        timer.cancel()
        if args.send_log and emulator.send_times is not None:
            Path(args.send_log).write_text("".join(
                f"{seq} {t!r}\n" for seq, t in emulator.send_times.items()))
        print(f"firmware emulator: stopped; {dict(emulator.stats)}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rthcp firmware-emulator", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_emulator_arguments(parser)
    return run_emulator(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
