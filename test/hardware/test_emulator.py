"""SerialBackend <-> firmware emulator, end to end over a real pseudo-terminal.

Each test runs the emulator (driving the twin at 50 Hz in real time) in a thread for about
a second; the assertions are on behaviour (sequence numbers, echoed voltages, flags,
counters), never on how fast anything was.
"""
import gc
import os
import re
import select
import shutil
import threading
import time

import numpy as np
import pytest

from rthcp_core.config import SafetyConfig, SerialConfig, TaskConfig
from rthcp_core.graph.bridge_logic import BridgeLogic
from rthcp_core.graph.safety import OVER_VOLTAGE, ROTOR_LIMIT, VELOCITY_LIMIT
from rthcp_core.hardware.backend import DeviceError, ProtocolVersionError
from rthcp_core.hardware.emulator import FaultInjection, FirmwareEmulator, main
from rthcp_core.hardware.protocol import StatusFlag
from rthcp_core.hardware.serial_backend import SerialBackend

from serial_helpers import stream

# Real 50 Hz clocks over a pty: on a CPU-starved machine (two loaded cores) a deadline can
# be missed once. A real defect fails all three tries.
pytestmark = pytest.mark.flaky(reruns=2)


@pytest.fixture
def emulator():
    emu = FirmwareEmulator(seed=0).start()
    yield emu
    emu.stop()


def backend_for(emu, **overrides) -> SerialBackend:
    """A backend on the emulator; the watchdog is long unless a test is about it, so a
    host starved of CPU (CI on 2 loaded cores) does not trip it by accident."""
    overrides.setdefault("watchdog_ms", 2000)
    return SerialBackend(SerialConfig(port=emu.port, **overrides), max_voltage_v=4.0)


def read_through_outage(backend, n, voltage_v=0.0, timeout_s=3.0):
    """Poll, commanding ``voltage_v`` after every read, until ``n`` States arrive; returns
    them and the number of empty reads."""
    samples, nones = [], 0
    deadline = time.monotonic() + timeout_s
    while len(samples) < n and time.monotonic() < deadline:
        sample = backend.read(0.05)
        if sample is None:
            nones += 1
        else:
            samples.append(sample)
        backend.write(voltage_v)
    return samples, nones


def read_after_fault(backend, before, inject, n):
    """Inject a fault and read through it: (States from before it, ``n`` from after, empty
    reads). States that continue ``before``'s sequence without a gap were sent before the
    fault took effect (still queued in the backend or in the kernel) and join ``before``;
    every fault here makes the sequence jump (ticks missed, or a reboot's restart)."""
    inject()
    before, after, empty = list(before), [], 0
    while len(after) < n:
        samples, nones = read_through_outage(backend, 1)
        empty += nones
        if not samples:
            break                                   # timed out: the test's asserts say so
        if not after and samples[0].seq == before[-1].seq + 1:
            before.append(samples[0])
        else:
            after.append(samples[0])
    return before, after, empty


def wait_until(predicate, timeout_s=1.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return False


def test_handshake_then_a_50_hz_stream_of_consecutive_states(emulator):
    with backend_for(emulator) as backend:
        diag = backend.diagnostics()
        assert diag["connected"] and diag["firmware"] == "rthcp-emulator 0.1.0 (protocol 1)"
        assert emulator.configured
        samples = stream(backend, 25, voltage_v=0.0)
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + 25))
    device_dt = np.diff([s.device_time_s for s in samples])
    assert np.median(device_dt) == pytest.approx(0.02, rel=0.1)   # the device's own clock
    assert all(s.flags & StatusFlag.CONFIGURED for s in samples)
    assert all(np.abs(s.angles_rad).max() < 0.5 for s in samples)  # hanging near the start
    assert backend.diagnostics()["parser"]["errors"] == 0


def test_polling_before_a_state_is_due_reads_the_same_stream(emulator):
    """spin_before_state_s: the host polls around each State's due time instead of
    sleeping in select; the stream it reads is the same, and reads happen while polling."""
    with backend_for(emulator, spin_before_state_s=0.004) as backend:
        samples = stream(backend, 40, voltage_v=0.0)
        diag = backend.diagnostics()
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + 40)) and diag["missed_ticks"] == 0
    assert diag["polled_reads"] > 0, diag
    with backend_for(emulator) as backend:                       # off by default
        stream(backend, 5)
        assert backend.diagnostics()["polled_reads"] == 0


def test_commands_are_applied_and_the_voltage_is_echoed(emulator):
    with backend_for(emulator) as backend:
        samples = stream(backend, 30, voltage_v=-1.5)
    echoed = [s.applied_voltage_v for s in samples[5:]]
    assert echoed == [-1.5] * len(echoed)
    assert samples[-1].angles_rad[0] > samples[0].angles_rad[0] + 0.2  # -V: theta grows
    assert samples[-1].velocities_rad_s[0] > 0.5                        # filtered rate


def test_the_firmware_clamps_to_the_configured_maximum(emulator):
    with backend_for(emulator) as backend:
        samples = stream(backend, 8, voltage_v=6.0)     # bypassing the safety layer
    assert samples[-1].applied_voltage_v == 4.0
    assert samples[-1].flags & StatusFlag.CLAMPED


def test_watchdog_zeroes_the_motor_when_commands_stop(emulator):
    with backend_for(emulator, watchdog_ms=200) as backend:
        assert stream(backend, 10, voltage_v=1.0)[-1].applied_voltage_v == 1.0
        quiet = stream(backend, 25)                      # no more commands for 0.5 s
        assert quiet[-1].applied_voltage_v == 0.0
        assert quiet[-1].flags & StatusFlag.WATCHDOG
        assert emulator.watchdog_tripped
        assert backend.faults["watchdog"] == 1
        assert stream(backend, 3, voltage_v=0.5)[-1].applied_voltage_v == 0.5
        assert not emulator.watchdog_tripped


def test_unplug_and_replug_is_recovered_and_reported(emulator):
    with backend_for(emulator, reconnect_backoff_s=0.02, reconnect_backoff_max_s=0.1) as backend:
        before, after, nones = read_after_fault(backend, stream(backend, 5, voltage_v=0.0),
                                                lambda: emulator.disconnect(0.3), 5)
        diag = backend.diagnostics()
    assert len(after) == 5 and nones >= 3
    assert after[0].seq > before[-1].seq + 10            # the device kept ticking meanwhile
    assert diag["outages"] == 1 and diag["reconnects"] == 1
    assert diag["outage_s_total"] > 0.25
    assert "disconnected" in diag["outage_cause"] or "Input/output" in diag["outage_cause"]
    assert diag["seq_gaps"] == 0                         # an outage, not an in-stream gap
    assert diag["missed_ticks"] == diag["outage_missed_ticks"] == \
        after[0].seq - before[-1].seq - 1                # every tick it sent meanwhile
    assert emulator.stats["pty_opens"] == 2


RESTARTED = (r"the device restarted \((?P<why>[^,]*), seq (?P<old>\d+) -> (?P<new>\d+)\); "
             r"its encoder counts now start from where the joints were.*restart the bridge")


def read_until_device_error(backend, voltage_v, timeout_s=3.0):
    """Read (commanding ``voltage_v``) until read() raises DeviceError; its message's match."""
    with pytest.raises(DeviceError, match=RESTARTED) as error:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            backend.read(0.05)
            backend.write(voltage_v)
    return re.search(RESTARTED, str(error.value))


def test_a_board_rebooted_by_the_unplug_lost_its_encoder_zero_and_stops_the_host():
    """The rotor is off centre (0.5 rad) when a USB-powered board reboots: its encoders
    count from 0 there. The host must not go on with the shifted zero: DeviceError, with
    the restart's counters and 0 V on the motor."""
    with FirmwareEmulator(seed=0, initial_state=[0.5, 0.0, 0.0, 0.0],
                          record_send_times=True) as emu:
        backend = backend_for(emu, reconnect_backoff_s=0.02, reconnect_backoff_max_s=0.1)
        backend.open()
        # 0.8 s of ticks first: the rebooted board's seq and clock must come back below them
        # even when a loaded host takes a while to reconnect and handshake
        before = stream(backend, 40, voltage_v=0.0)
        emu.disconnect(0.3, reboot=True)
        seen = read_until_device_error(backend, 0.0)
        diag = backend.diagnostics()
        assert wait_until(lambda: emu.output_voltage_v == 0.0)
        rebooted = emu.state_log[0]                   # the new session's first State
    assert emu.stats["reboots"] == 1 and backend.phase == "closed"
    assert seen["why"] == "its tick count or clock went back"
    assert int(seen["old"]) >= before[-1].seq > int(seen["new"])
    assert diag["seq_resets"] == diag["device_restarts"] == 1
    assert diag["missed_ticks"] == diag["outage_missed_ticks"] == int(seen["new"])
    assert before[-1].angles_rad[0] > 0.4                    # > 130 counts off centre ...
    assert abs(rebooted.rotor_counts) <= 2 and abs(rebooted.pendulum_counts) <= 2  # ... 0


def test_a_firmware_reset_behind_an_open_port_stops_the_host_at_0_v(emulator):
    with backend_for(emulator) as backend:
        stream(backend, 5, voltage_v=0.5)
        assert wait_until(lambda: emulator.output_voltage_v == 0.5)
        emulator.reboot()
        seen = read_until_device_error(backend, 0.5)
        diag = backend.diagnostics()
    assert seen["why"] == "it lost its Config" and emulator.stats["reboots"] == 1
    assert diag["device_restarts"] == 1 and diag["outages"] == 0
    assert diag["missed_ticks"] == int(seen["new"])
    assert emulator.stats["configs"] == 1 and emulator.output_voltage_v == 0.0


def test_a_reboot_zeroes_the_encoders_where_the_joints_are():
    """A real board's counters are 0 at power-on: after a reboot the counts are relative
    to where the joints were then. Firmware logic driven directly (no thread, no pty)."""
    emu = FirmwareEmulator(seed=0)
    emu.state_log = {}
    counts_per_rad = 2048 / (2 * np.pi)

    def joints_at(theta, alpha):
        emu._step_physics()                  # the last tick's motion; the joints end up here
        emu._obs = np.array([theta, alpha, 0.0, 0.0])

    emu._obs = np.array([1.5, 1.0, 0.0, 0.0])
    emu._tick(0.0)
    assert (emu.state_log[0].rotor_counts, emu.state_log[0].pendulum_counts) == \
        (round(1.5 * counts_per_rad), round(1.0 * counts_per_rad))   # from the start's zero
    joints_at(1.5, 1.0)
    emu._reboot(0.01)
    emu._tick(0.01)
    assert (emu.state_log[0].rotor_counts, emu.state_log[0].pendulum_counts) == (0, 0)
    joints_at(1.6, 0.8)
    emu._tick(0.03)
    assert (emu.state_log[1].rotor_counts, emu.state_log[1].pendulum_counts) == \
        (round(0.1 * counts_per_rad), round(-0.2 * counts_per_rad))


def test_a_delayed_line_keeps_the_order_of_every_frame():
    """delay_s holds every outgoing frame, in order: a State made before the Hello answer
    arrives before it (a serial line cannot reorder), and the Config echo after both."""
    from rthcp_core.hardware.protocol import Config, Hello, StreamParser
    emu = FirmwareEmulator(seed=0, faults=FaultInjection(delay_s=0.05))
    emu._open_pty()
    try:
        now = time.monotonic()
        emu._tick(now)                               # an unconfigured State
        emu._handle(Hello(1, "rthcp-host"), now)
        emu._handle(Config(2048, 4000, 100), now)
        emu._tick(now)
        assert not select.select([emu._slave], [], [], 0)[0]   # nothing before the delay
        emu._flush(now + 1.0)
        data = b""
        while select.select([emu._slave], [], [], 0.2)[0]:
            data += os.read(emu._slave, 4096)
    finally:
        emu._close_pty()
        shutil.rmtree(emu._own_dir, ignore_errors=True)
    kinds = [type(m).__name__ for m in StreamParser().feed(data)]
    assert kinds == ["State", "Hello", "Config", "State"], kinds
    assert emu.stats["states_sent"] == 2


def test_a_refused_config_or_a_mismatched_hello_forgets_the_command():
    """As the C firmware (device_forget_command): a refused Config and a Hello of another
    version leave no CLAMPED or WATCHDOG flag and no Command, only 0 V."""
    from rthcp_core.hardware.protocol import Command, Config, Hello
    stale = StatusFlag.CLAMPED | StatusFlag.WATCHDOG
    for refusal in (Config(2048, 20000, 100), Hello(2, "rthcp-host")):
        emu = FirmwareEmulator(seed=0)
        emu.state_log = {}
        emu._handle(Hello(1, "rthcp-host"), 0.0)
        emu._handle(Config(2048, 4000, 100), 0.0)
        emu._handle(Command(0, 5000), 0.0)             # clamped to 4 V
        emu._tick(0.01)
        emu._tick(0.2)                                 # the 100 ms watchdog trips
        assert emu.state_log[1].flags & stale == stale
        emu._handle(refusal, 0.21)
        for k, now in ((2, 0.22), (3, 0.24)):
            emu._tick(now)
            state = emu.state_log[k]
            assert not state.flags & stale and state.applied_voltage_mv == 0, (refusal, state)
            assert not state.flags & StatusFlag.CONFIGURED
        assert not emu.watchdog_tripped and emu._last_command_s is None
        emu._handle(Hello(1, "rthcp-host"), 0.25)      # configured again: still 0 V, unarmed
        emu._handle(Config(2048, 4000, 100), 0.25)
        emu._tick(0.5)
        assert emu.state_log[4].applied_voltage_mv == 0 and not emu.state_log[4].flags & stale


def test_writes_from_another_thread_survive_an_unplug(emulator):
    errors, stop = [], threading.Event()

    def writer(backend):
        while not stop.is_set():
            try:
                backend.write(0.1)
            except Exception as exc:  # noqa: BLE001 - the test reports it
                errors.append(exc)
            time.sleep(0.002)

    with backend_for(emulator, reconnect_backoff_s=0.02) as backend:
        thread = threading.Thread(target=writer, args=(backend,))
        thread.start()
        try:
            stream(backend, 3)
            emulator.disconnect(0.2)
            deadline = time.monotonic() + 3.0
            while backend.diagnostics()["reconnects"] == 0:
                assert time.monotonic() < deadline, backend.diagnostics()
                backend.read(0.05)
            assert stream(backend, 5)[-1].applied_voltage_v == 0.1
        finally:
            stop.set()
            thread.join()
    assert errors == []


def test_a_short_stall_is_an_outage_on_the_open_port_and_no_tick_is_discarded(emulator):
    with backend_for(emulator, stall_timeout_s=0.1, stall_reopen_s=2.0) as backend:
        before, after, nones = read_after_fault(backend, stream(backend, 3, voltage_v=0.0),
                                                lambda: emulator.stall(0.35), 3)
        diag = backend.diagnostics()
    assert len(after) == 3 and nones >= 2
    assert diag["outages"] == 1 and diag["stalls"] == 1 and diag["stall_recoveries"] == 1
    assert diag["reconnects"] == 0 and emulator.stats["pty_opens"] == 1
    assert diag["missed_ticks"] == after[0].seq - before[-1].seq - 1 > 10
    assert "stalled" in diag["outage_cause"] and diag["outage_s_total"] > 0.1


def test_a_long_stall_reopens_the_port_and_recovers(emulator):
    with backend_for(emulator, stall_timeout_s=0.1, stall_reopen_s=0.2, reconnect_backoff_s=0.02,
                     handshake_timeout_s=0.5) as backend:
        stream(backend, 3, voltage_v=0.0)
        emulator.stall(0.4)
        got = None
        deadline = time.monotonic() + 3.0
        while got is None or backend.diagnostics()["outages"] == 0:
            assert time.monotonic() < deadline, backend.diagnostics()
            got = backend.read(0.05)
        stream(backend, 3, voltage_v=0.0)
        diag = backend.diagnostics()
    assert diag["outages"] == 1 and diag["reconnects"] == 1
    assert "stalled" in diag["outage_cause"]


def test_a_protocol_version_mismatch_is_refused_clearly():
    with FirmwareEmulator(protocol_version=2) as emu:
        backend = backend_for(emu)
        with pytest.raises(ProtocolVersionError, match="protocol version 2, this host speaks 1"):
            backend.open()
        assert backend.phase == "closed" and not emu.configured


def test_a_config_the_firmware_refuses_is_reported(emulator):
    backend = SerialBackend(SerialConfig(port=emulator.port), max_voltage_v=24.0)
    with pytest.raises(DeviceError, match="max_voltage_mv=24000"):
        backend.open()


def test_corrupted_dropped_and_garbage_frames_are_survived_and_counted():
    faults = FaultInjection(corrupt_probability=0.15, drop_probability=0.1,
                            garbage_probability=0.2)
    with FirmwareEmulator(seed=1, faults=faults) as emu:
        with backend_for(emu) as backend:
            samples = stream(backend, 50, voltage_v=0.0)
            diag = backend.diagnostics()
    seqs = np.array([s.seq for s in samples])
    assert (np.diff(seqs) >= 1).all()
    assert diag["missed_ticks"] == seqs[-1] - seqs[0] + 1 - len(seqs)
    assert diag["missed_ticks"] > 0 and diag["parser"]["crc_errors"] + \
        diag["parser"]["bad_length"] + diag["parser"]["unknown_type"] > 0
    assert all(np.isfinite(s.state).all() and np.abs(s.velocities_rad_s).max() < 5.0
               for s in samples)                     # gaps do not fake velocity spikes


def bridge_logic_for(backend, config=None) -> BridgeLogic:
    """What the serial bridge node ticks: a reset (homing) first, then one episode."""
    return BridgeLogic(backend, TaskConfig(), config or SafetyConfig(), simulated=False,
                       auto_reset=False)


def tick_until(logic, done, n):
    outcomes = []
    for _ in range(n):
        outcomes.append(logic.tick(0.2))
        assert outcomes[-1] is not None, "no State within 0.2 s"
        if done(outcomes[-1]):
            break
    return outcomes


def test_safety_trips_leave_zero_volts_on_the_device():
    # a trip ends the episode only where it comes before the task's termination (the rotor
    # limit is at or past the task's): here a low rotor velocity limit
    config = SafetyConfig(rotor_velocity_limit_rad_s=4.0)
    with FirmwareEmulator(seed=0, initial_state=[0.0, 0.0, 0.0, 0.0]) as emu:
        with backend_for(emu) as backend:
            logic = bridge_logic_for(backend, config)
            homed = tick_until(logic, lambda o: o.start is not None, 200)
            assert homed[-1].start is not None and logic.phase == "episode"
            assert logic.command(9.0) == (0.0, OVER_VOLTAGE)
            ticks = [logic.tick(0.2) for _ in range(3)]
            assert all(t.sample.applied_voltage_v == 0.0 for t in ticks)

            def push_out(outcome):             # a command for the next tick, as a policy's
                logic.command(-3.0)
                return outcome.trip is not None
            logic.command(-3.0)
            driven = tick_until(logic, push_out, 150)
            trip = driven[-1]
            assert driven[-2].voltage_v == -3.0 and driven[-2].sample.applied_voltage_v == -3.0
            assert trip.trip == VELOCITY_LIMIT and trip.voltage_v == 0.0
            assert trip.end is not None and trip.end.terminated and logic.phase == "idle"
            for _ in range(3):
                assert logic.command(-3.0) is None     # the policy keeps asking: refused
                tick = logic.tick(0.2)
            assert tick.voltage_v == 0.0 and tick.sample.applied_voltage_v == 0.0
            assert emu.output_voltage_v == 0.0


def test_homing_through_the_safety_layer_brings_a_tripped_rotor_home():
    config = SafetyConfig()
    with FirmwareEmulator(initial_state=[2.05, 0.2, 0.0, 0.0]) as emu:
        with backend_for(emu) as backend:
            logic = bridge_logic_for(backend, config)
            outcomes = tick_until(logic, lambda o: o.start is not None, 600)
    assert outcomes[0].trip == ROTOR_LIMIT                    # starts beyond the limit
    assert outcomes[0].voltage_v > 0.0                        # ... pushed back inwards
    assert logic.homing.succeeded, logic.homing.phase
    start = outcomes[-1]
    assert start.start is not None and start.trip is None
    assert abs(start.sample.angles_rad[0]) < config.homing_tolerance_rad


@pytest.mark.parametrize("exit_path", ["close", "context_exception", "del", "read_exception"])
def test_every_shutdown_path_commands_zero_volts(emulator, exit_path):
    # A long watchdog: a 0 V output within 0.5 s can only come from an explicit command.
    backend = backend_for(emulator, watchdog_ms=5000)
    if exit_path == "read_exception":
        backend.open()
        stream(backend, 5, voltage_v=2.0)
        assert wait_until(lambda: emulator.output_voltage_v == 2.0)

        def broken(data):
            raise RuntimeError("a bug below read()")
        backend._parser.feed = broken
        with pytest.raises(RuntimeError, match="a bug"):
            while True:
                backend.read(0.2)
    elif exit_path == "context_exception":
        with pytest.raises(RuntimeError):
            with backend:
                stream(backend, 5, voltage_v=2.0)
                assert wait_until(lambda: emulator.output_voltage_v == 2.0)
                raise RuntimeError("the learner crashed")
    else:
        backend.open()
        stream(backend, 5, voltage_v=2.0)
        assert wait_until(lambda: emulator.output_voltage_v == 2.0)
        if exit_path == "close":
            backend.close()
            backend.close()                            # twice is harmless
        else:
            del backend
            gc.collect()
    assert wait_until(lambda: emulator.output_voltage_v == 0.0, 0.5)
    assert not emulator.watchdog_tripped


def test_cli_prints_the_pty_path_and_refuses_without_pty(capsys):
    assert main(["--pty", "--duration-s", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "open /" in out and "protocol v1" in out
    assert main([]) == 2
    assert "--pty" in capsys.readouterr().err


def test_a_host_descheduled_during_a_write_does_not_make_it_an_outage(emulator, monkeypatch):
    import serial.serialutil

    # pyserial's write() looks at the clock right after os.write: as if 50 ms had passed
    monkeypatch.setattr(serial.serialutil.Timeout, "expired", lambda self: True)
    with backend_for(emulator) as backend:
        samples = stream(backend, 10, voltage_v=1.0)
        diag = backend.diagnostics()
    assert diag["outages"] == 0 and diag["commands"] == 10
    assert samples[-1].applied_voltage_v == 1.0


def test_a_device_that_stops_taking_bytes_is_a_write_timeout():
    import os
    import tty

    import serial
    master, slave = os.openpty()
    tty.setraw(slave)
    port = serial.Serial(os.ttyname(slave), timeout=0, write_timeout=0.05)
    backend = SerialBackend(SerialConfig(write_timeout_s=0.05))
    try:
        with pytest.raises(serial.SerialTimeoutException, match="not taking bytes"):
            for _ in range(10_000):                 # nobody reads the other end: it fills up
                backend._write_port(port, bytes(1024))
    finally:
        port.close()
        os.close(master)
        os.close(slave)


def test_a_new_config_starts_from_zero_volts_with_the_watchdog_unarmed():
    """A Config (a reconnecting host) must not leave the previous Command driving the
    motor: the watchdog only arms with the next Command, so nothing would ever stop it.
    The firmware logic is driven directly on a virtual clock (no thread, no pty)."""
    from rthcp_core.hardware.protocol import Command, Config, Hello
    emu = FirmwareEmulator(seed=0)
    emu.state_log = {}
    try:
        emu._handle(Hello(1, "rthcp-host"), 0.0)
        emu._handle(Config(2048, 4000, 100), 0.0)
        emu._handle(Command(1, 6000), 0.01)
        emu._tick(0.02)
        assert emu.state_log[0].applied_voltage_mv == 4000
        assert emu.state_log[0].flags & StatusFlag.CLAMPED
        emu._handle(Config(2048, 4000, 100), 0.03)
        for k, now in enumerate((0.04, 0.5, 1.0), start=1):
            emu._tick(now)
            state = emu.state_log[k]
            assert state.applied_voltage_mv == 0, (now, state)
            assert not state.flags & (StatusFlag.CLAMPED | StatusFlag.WATCHDOG), (now, state)
    finally:
        emu.stop()


def test_a_reboot_clears_the_version_mismatch_flag():
    """As the C core (device init): the flag reports the latest Hello since power-on, so a
    rebooted board that has heard no Hello yet does not report VERSION_MISMATCH."""
    from rthcp_core.hardware.protocol import Hello
    emu = FirmwareEmulator(seed=0)
    emu.state_log = {}
    emu._handle(Hello(2, "other-host"), 0.0)           # a host of another version
    emu._tick(0.0)
    assert emu.state_log[0].flags & StatusFlag.VERSION_MISMATCH
    emu._reboot(0.01)
    emu._tick(0.02)
    assert not emu.state_log[0].flags & StatusFlag.VERSION_MISMATCH
    emu._handle(Hello(2, "other-host"), 0.03)          # the latest Hello decides
    emu._tick(0.04)
    assert emu.state_log[1].flags & StatusFlag.VERSION_MISMATCH
    emu._handle(Hello(1, "rthcp-host"), 0.05)
    emu._tick(0.06)
    assert not emu.state_log[2].flags & StatusFlag.VERSION_MISMATCH
