"""SerialBackend without hardware: its clock, rates, errors, and scripted ports.

The serial backend against the firmware emulator over a pty is in test_emulator.py.
"""
import math
import os
import threading
import time

import numpy as np
import pytest

from rthcp_core.config import SerialConfig
from rthcp_core.hardware import protocol as proto
from rthcp_core.hardware.backend import DeviceError
from rthcp_core.hardware.serial_backend import DeviceClock, SerialBackend
from rthcp_core.system.sensing import VelocityFilter
from rthcp_core.validation import InvalidInput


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
    with pytest.raises(ValueError, match="spin_before_state_s.*half the device period"):
        SerialConfig(spin_before_state_s=0.015)


# --------------------------------------------------------------------------- serial, scripted

class ScriptedPort:
    """A device behind a pipe, driven by the test: answers Hello and Config at once, sends
    the States it is given; ``unplug()`` makes the next read fail as a vanished USB port."""

    def __init__(self, states=()):
        self._r, self._w = os.pipe()
        self._parser = proto.StreamParser()
        self._pending = list(states)
        self.commands: list[int] = []
        self.configs = 0

    def fileno(self):
        self._require_open()
        return self._r

    def _require_open(self):
        """A port closed by another thread (the backend's write path, on an outage) fails
        as a closed descriptor does: os.read and select raise EBADF."""
        if self._r is None:
            raise OSError(9, "Bad file descriptor (port closed)")

    def reset_input_buffer(self):
        pass

    def write(self, data):
        for msg in self._parser.feed(data):
            if isinstance(msg, proto.Hello):
                os.write(self._w, proto.encode(proto.Hello(1, "scripted", (0, 0, 1))))
            elif isinstance(msg, proto.Config):
                self.configs += 1
                os.write(self._w, proto.encode(msg))
                self.send(self._pending)
            elif isinstance(msg, proto.Command):
                self.commands.append(msg.voltage_mv)
        return len(data)

    def send(self, states):
        os.write(self._w, b"".join(proto.encode(s) for s in states))

    def unplug(self):
        os.close(self._w)       # the read end turns readable and returns no data
        self._w = None

    def read(self, size):
        fd = self._r          # read once: another thread may close the port meanwhile,
        if fd is None:        # and a closed descriptor fails with EBADF, an OSError
            self._require_open()
        data = os.read(fd, size)
        if not data:
            raise OSError(5, "Input/output error (unplugged)")
        return data

    def flush(self):
        pass

    def close(self):
        for fd in (self._r, self._w):
            if fd is not None:
                os.close(fd)
        self._r = self._w = None


def _states(seqs, t0_us=0):
    return [proto.State(seq, t0_us + 20_000 * i, 10 * seq, 0, 0, proto.StatusFlag.CONFIGURED)
            for i, seq in enumerate(seqs)]


def _scripted_backend(ports, **overrides):
    opened = []

    def factory(**kwargs):
        opened.append(ports[len(opened)])
        return opened[-1]

    overrides.setdefault("reconnect_backoff_s", 0.01)
    backend = SerialBackend(SerialConfig(port="scripted", **overrides), serial_factory=factory)
    return backend, opened


def _read_n(backend, n, timeout_s=2.0):
    samples, deadline = [], time.monotonic() + timeout_s
    while len(samples) < n:
        assert time.monotonic() < deadline, backend.diagnostics()
        sample = backend.read(0.05)
        if sample is not None:
            samples.append(sample)
    return samples


def test_ticks_lost_across_a_reconnect_are_missed_ticks():
    first = ScriptedPort(_states(range(10)))
    second = ScriptedPort(_states(range(17, 22), t0_us=17 * 20_000))  # the device kept ticking
    backend, opened = _scripted_backend([first, second])
    with backend:
        before = _read_n(backend, 10)
        first.unplug()
        after = _read_n(backend, 5)
        diag = backend.diagnostics()
    assert [s.seq for s in before + after] == list(range(10)) + list(range(17, 22))
    assert diag["outages"] == 1 and diag["reconnects"] == 1 and len(opened) == 2
    assert diag["missed_ticks"] == 7 and diag["outage_missed_ticks"] == 7
    assert diag["seq_gaps"] == 0 and diag["seq_resets"] == 0


def restarted(why: str) -> str:
    """The DeviceError a restart raises: how it was seen, what it means, what to do."""
    return (rf"the device restarted \({why}.*\); its encoder counts now start from where "
            r"the joints were.*0 V.*Centre the rotor, let the pendulum hang still, and "
            "restart the bridge")


def test_a_device_that_rebooted_during_the_outage_lost_its_angle_references():
    """A rebooted board's encoders count from 0 where the joints were at the reboot: going
    on would shift both zeros (here the rotor's by 1.5 rad), so it is a DeviceError, after
    the restart's counters and with 0 V commanded; the backend will not open again."""
    rotor_counts = round(1.5 / (2 * math.pi / 2048))
    first = ScriptedPort([proto.State(100 + k, 2_000_000 + 20_000 * k, rotor_counts, 0, 0,
                                      proto.StatusFlag.CONFIGURED) for k in range(10)])
    second = ScriptedPort(_states(range(3, 8), t0_us=3 * 20_000))     # seq and clock restarted
    backend, opened = _scripted_backend([first, second])

    def tick(timeout_s):
        sample = backend.read(timeout_s)
        if sample is not None:
            backend.write(0.0)                      # a bridge's tick: 0 V, no command
        return sample
    with backend:
        before = [tick(0.5) for _ in range(10)]
        assert before[-1].angles_rad[0] == pytest.approx(1.5, abs=0.01)
        first.unplug()
        with pytest.raises(DeviceError, match=restarted("its tick count or clock went back")):
            while True:
                tick(0.05)
        diag = backend.diagnostics()
    assert diag["phase"] == "closed" and len(opened) == 2 and second.commands == [0]
    assert diag["missed_ticks"] == diag["outage_missed_ticks"] == 3
    assert diag["seq_resets"] == diag["device_restarts"] == 1 and diag["states"] == 10
    assert "restarted" in diag["last_error"]
    with pytest.raises(DeviceError, match=restarted("")):
        backend.open()                              # the references are still lost
    assert len(opened) == 2


def test_the_first_state_of_a_backend_is_no_restart_and_an_in_stream_gap_is_counted():
    port = ScriptedPort(_states([0, 1, 4, 5]))
    backend, _ = _scripted_backend([port])
    with backend:
        assert [s.seq for s in _read_n(backend, 4)] == [0, 1, 4, 5]
        diag = backend.diagnostics()
    assert diag["seq_resets"] == diag["device_restarts"] == 0
    # in-stream: a gap of 2 ticks is one gap and 2 missed ticks
    port = ScriptedPort(_states([0, 1, 4, 5]))
    backend, _ = _scripted_backend([port])
    with backend:
        assert [s.seq for s in _read_n(backend, 4)] == [0, 1, 4, 5]
        diag = backend.diagnostics()
    assert diag["seq_gaps"] == 1 and diag["missed_ticks"] == 2 and diag["outages"] == 0


def test_a_host_that_was_not_scheduled_reads_what_arrived_instead_of_reconnecting():
    port = ScriptedPort(_states([0]))
    backend, opened = _scripted_backend([port], stall_timeout_s=0.2)
    with backend:
        _read_n(backend, 1)
        port.send(_states([1], t0_us=20_000))
        backend._last_rx -= 5.0          # as if this thread had been descheduled for 5 s
        sample = backend.read(0.5)
        diag = backend.diagnostics()
    assert sample is not None and sample.seq == 1
    assert diag["outages"] == 0 and diag["stalls"] == 0 and len(opened) == 1


def test_a_silent_device_is_a_stall_on_the_open_port_then_a_reopen():
    port = ScriptedPort(_states([0]))
    spare = ScriptedPort(_states([40], t0_us=40 * 20_000))
    backend, opened = _scripted_backend([port, spare], stall_timeout_s=0.1, stall_reopen_s=0.4)
    with backend:
        _read_n(backend, 1)
        assert backend.read(0.2) is None
        diag = backend.diagnostics()
        assert backend.phase == "stalled" and diag["outages"] == 1 and diag["stalls"] == 1
        assert not diag["connected"] and len(opened) == 1
        backend.write(1.0)                 # dropped: the firmware watchdog holds 0 V
        backend.write(0.0)                 # 0 V always goes out while the port is open
        assert port.commands == [0] and diag["writes_dropped"] == 0
        port.send(_states([12], t0_us=12 * 20_000))
        assert backend.read(0.5).seq == 12
        diag = backend.diagnostics()
        assert backend.phase == "streaming" and diag["stall_recoveries"] == 1
        assert diag["missed_ticks"] == 11 and diag["reconnects"] == 0 and len(opened) == 1
        assert diag["outage_s_total"] > 0.0 and diag["outage_s_current"] == 0.0
        # silence beyond stall_reopen_s: the port is reopened
        sample = _read_n(backend, 1, timeout_s=3.0)[0]
        diag = backend.diagnostics()
    assert sample.seq == 40 and len(opened) == 2
    assert diag["outages"] == 2 and diag["reconnects"] == 1 and diag["missed_ticks"] == 11 + 27
    assert "stalled" in diag["outage_cause"] and "reopening" in diag["last_error"]


def test_a_device_that_lost_its_config_while_streaming_restarted_and_is_an_error():
    port = ScriptedPort(_states(range(5), t0_us=1_000_000))
    backend, _ = _scripted_backend([port])
    with backend:
        _read_n(backend, 5)
        # it restarted behind the open port: unconfigured States from 0, here from seq 2
        port.send([proto.State(k, 20_000 * k, 0, 0, 0, 0) for k in (2, 3)])
        with pytest.raises(DeviceError, match=restarted("it lost its Config")):
            _read_n(backend, 1)
        diag = backend.diagnostics()
    assert diag["device_restarts"] == diag["seq_resets"] == 1 and diag["missed_ticks"] == 2
    assert port.configs == 1 and port.commands == [0] and diag["outages"] == 0


class _RestartingPort(ScriptedPort):
    """Answers the first Config with unconfigured States (a board that reset just after
    the handshake, before any State reached the host); configured States after that."""

    def write(self, data):
        n = super().write(data)
        if self.configs == 1:
            self._pending = _states(range(3, 6), t0_us=60_000)
        return n


def test_a_config_lost_before_the_first_state_is_configured_again():
    port = _RestartingPort([proto.State(k, 20_000 * k, 0, 0, 0, 0) for k in range(2)])
    backend, _ = _scripted_backend([port])
    with backend:
        after = _read_n(backend, 3)
        diag = backend.diagnostics()
    assert [s.seq for s in after] == [3, 4, 5] and port.configs == 2
    assert diag["device_restarts"] == 1 and diag["seq_resets"] == 0
    assert diag["states_before_handshake"] >= 1 and diag["outages"] == 0


def test_a_duplicated_state_is_delivered_once():
    port = ScriptedPort(_states([0, 1]) + _states([1], t0_us=20_000) + _states([2], 40_000))
    backend, _ = _scripted_backend([port])
    with backend:
        assert [s.seq for s in _read_n(backend, 3)] == [0, 1, 2]
        assert backend.diagnostics()["duplicate_states"] == 1


def test_a_late_hello_answer_while_streaming_is_not_a_restart():
    """A host that resent Hello just before reopening the port can get the device's answer
    to it after the new handshake. The device kept ticking: no new session, no handshake."""
    port = ScriptedPort(_states(range(480, 485), t0_us=480 * 20_000))   # up for 9.6 s
    backend, _ = _scripted_backend([port])
    with backend:
        _read_n(backend, 5)
        port.send([proto.Hello(1, "scripted", (0, 0, 1))] +
                  _states(range(485, 488), t0_us=485 * 20_000))
        after = _read_n(backend, 3)
        diag = backend.diagnostics()
    assert [s.seq for s in after] == [485, 486, 487] and port.configs == 1
    assert diag["late_hellos"] == 1 and diag["seq_resets"] == 0
    assert diag["device_restarts"] == 0 and diag["missed_ticks"] == 0


def test_a_device_that_restarted_and_passed_its_old_count_during_an_outage():
    """Seq and device time both moved on across the outage, but the device's clock by 4 s
    less than the host's: it restarted (up 4.1 s before, 6 s since), and its ticks count
    from 0: a restart, so an error."""
    first = ScriptedPort(_states(range(200, 205), t0_us=200 * 20_000))
    second = ScriptedPort(_states(range(300, 303), t0_us=300 * 20_000))
    backend, _ = _scripted_backend([first, second])
    with backend:
        _read_n(backend, 5)
        backend._last_stamp_s -= 6.0                # the last State came 6 s ago
        first.unplug()
        with pytest.raises(DeviceError, match=restarted(r"its clock fell 4\.\d s behind")):
            _read_n(backend, 1)
        diag = backend.diagnostics()
    assert diag["seq_resets"] == 1 and diag["missed_ticks"] == 300
    assert diag["outage_missed_ticks"] == 300 and second.commands == [0]


def _device_up_for_an_hour(n):
    seq0 = 180_000
    return seq0 + n, ScriptedPort(_states(range(seq0, seq0 + n), t0_us=seq0 * 20_000))


def test_a_state_read_late_before_a_stall_does_not_make_a_restart():
    """The last State before the silence was read 0.7 s late (the host was busy): the
    device's clock then moves on further than the host's read times did. Same device."""
    seq, port = _device_up_for_an_hour(5)
    backend, _ = _scripted_backend([port])
    with backend:
        _read_n(backend, 5)
        t_sent = time.monotonic()
        port.send(_states([seq], t0_us=seq * 20_000))
        time.sleep(0.7)
        assert backend.read(0.05).seq == seq
        assert backend.read(0.6) is None and backend.phase == "stalled"
        resumed = seq + round((time.monotonic() - t_sent) / 0.02)
        port.send(_states([resumed], t0_us=resumed * 20_000))
        assert backend.read(0.5).seq == resumed
        diag = backend.diagnostics()
    assert diag["stall_recoveries"] == 1 and diag["seq_resets"] == 0
    assert diag["missed_ticks"] == diag["outage_missed_ticks"] == resumed - seq - 1


def test_the_first_state_after_a_stall_read_late_does_not_make_a_restart():
    last, port = _device_up_for_an_hour(5)
    backend, _ = _scripted_backend([port])
    with backend:
        _read_n(backend, 5)
        t_last = time.monotonic()
        assert backend.read(0.6) is None and backend.phase == "stalled"
        seq = last - 1 + round((time.monotonic() - t_last) / 0.02)
        port.send(_states([seq], t0_us=seq * 20_000))
        time.sleep(0.6)                                   # the host was busy meanwhile
        assert backend.read(0.5).seq == seq
        diag = backend.diagnostics()
    assert diag["seq_resets"] == 0 and diag["missed_ticks"] == seq - last


class _BlockingPort(ScriptedPort):
    """Stops taking bytes on request: a write blocks, then fails."""
    block = False

    def write(self, data):
        if self.block:
            time.sleep(0.3)
            raise OSError(110, "write blocked (device not taking bytes)")
        return super().write(data)


def test_an_outage_seen_by_a_write_during_a_stall_still_reconnects():
    """write() in another thread (the bridge's command callback) fails while read() judges
    the same silence a stall: the stall must not overwrite the write's outage, which would
    leave the backend 'stalled' with no port, never reconnecting."""
    port = _BlockingPort(_states(range(3)))
    spare = ScriptedPort(_states([500], t0_us=500 * 20_000))
    backend, opened = _scripted_backend([port, spare], stall_timeout_s=0.5,
                                        stall_reopen_s=1.0)
    with backend:
        _read_n(backend, 3)
        port.block = True
        writer = threading.Timer(0.35, backend.write, args=(1.0,))   # lands in the silence
        writer.start()
        got, deadline = [], time.monotonic() + 4.0
        while 500 not in got and time.monotonic() < deadline:
            sample = backend.read(0.1)
            if sample is not None:
                got.append(sample.seq)
        writer.join()
        diag = backend.diagnostics()
    assert got == [500] and len(opened) == 2, diag
    assert diag["reconnects"] == 1


def test_a_device_clock_slower_than_the_drift_allowance_falls_behind_unless_configured():
    """A ceramic resonator (Arduino Mega) can run 0.3 % slow: with the crystal-sized 200 ppm
    allowance the stamps fall seconds behind in an hour; clock_drift_ppm covers it."""
    def worst_lag_s(drift_ppm):
        clock = DeviceClock(drift_ppm)
        rng = np.random.default_rng(0)
        worst = 0.0
        for k in range(0, 180_000, 10):                 # an hour at 50 Hz, every 10th State
            device_s = k * 0.02
            host_s = device_s * 1.003 + 5.0             # the device clock 3,000 ppm slow
            stamp = clock.map(device_s, host_s + rng.exponential(0.002))
            worst = max(worst, host_s - stamp)
        return worst

    assert worst_lag_s(200.0) > 2.0
    assert worst_lag_s(5000.0) < 0.01
    assert SerialBackend(SerialConfig(clock_drift_ppm=5000.0))._clock.drift == 5e-3
    with pytest.raises(ValueError, match="clock_drift_ppm = 30000.0"):
        SerialConfig(clock_drift_ppm=30000.0)


def test_one_lost_port_reported_by_both_threads_backs_off_once():
    """The command thread's write and the read loop's select both fail when the USB port
    vanishes; the second report must not double the backoff again (or push the reconnect
    further out), while a failed reconnect attempt still does."""
    backend, _ = _scripted_backend([ScriptedPort(_states(range(3)))],
                                   reconnect_backoff_s=0.5, reconnect_backoff_max_s=8.0)
    with backend:
        _read_n(backend, 3)
        now = time.monotonic()
        backend._outage(OSError(5, "write failed"), now)
        first_attempt = backend._next_attempt
        backend._outage(OSError(5, "select failed"), now + 0.01)       # the same loss
        assert backend._next_attempt == first_attempt == now + 0.5
        assert backend.diagnostics()["outages"] == 1
        backend._outage(OSError(2, "no such port"), first_attempt)     # the retry failed
        assert backend._next_attempt == pytest.approx(first_attempt + 1.0)


def test_serial_midpoint_rates_are_the_twins_for_the_same_counts_and_voltages():
    # task.velocity_estimate: midpoint on the robot path forms the rates exactly as the
    # twin a policy learned on: from the counts, with the voltage held since the last State
    # (a State reports the voltage applied from its own measurement on)
    from rthcp_core.config import RunConfig
    from rthcp_core.system.twin import make_env
    config = RunConfig()
    config.task.velocity_estimate = "midpoint"
    env = make_env(config)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    volts_mv = [int(v) for v in rng.integers(-4000, 4001, size=40)]
    counts_per_rad = 2048 / (2 * math.pi)
    twin_rates, states = [], []
    for k, mv in enumerate(volts_mv):
        counts = np.rint(obs[:2] * counts_per_rad).astype(int)
        states.append(proto.State(k, 20_000 * k, int(counts[0]), int(counts[1]), mv,
                                  proto.StatusFlag.CONFIGURED))
        obs, *_ = env.step([mv / 4000])
        twin_rates.append(obs[2:])
    port = ScriptedPort(states)
    backend = SerialBackend(SerialConfig(port="scripted"), serial_factory=lambda **_: port,
                            velocity_estimate="midpoint", params=config.physics)
    with backend:
        samples = _read_n(backend, len(states))
    # State k + 1 holds the angles after the twin's step k: the same rates
    for k in range(len(states) - 1):
        np.testing.assert_allclose(samples[k + 1].velocities_rad_s, twin_rates[k], atol=1e-9)
    assert samples[1].applied_voltage_v == pytest.approx(volts_mv[1] / 1000)


# --------------------------------------------------------------------------- close() is final

def test_close_from_another_thread_while_read_waits_stays_closed():
    """close() while read() waits in the other thread: the reader's wake-up on the released
    port counts no outage and reopens no port (no handshake, no stream); 'closed' is final."""
    from rthcp_core.hardware import serial_backend
    first = ScriptedPort(_states([0]))
    second = ScriptedPort(_states([60], t0_us=60 * 20_000))
    backend, opened = _scripted_backend([first, second], stall_timeout_s=5.0,
                                        stall_reopen_s=5.0)
    backend.open()
    _read_n(backend, 1)
    errors: list[BaseException] = []

    def reader():
        try:
            backend.read(1.0)
        except DeviceError as exc:
            errors.append(exc)
    thread = threading.Thread(target=reader)
    thread.start()
    time.sleep(0.1)                                  # the reader waits in select
    backend.close()
    thread.join(timeout=3.0)
    assert not thread.is_alive()
    assert len(errors) == 1 and "closed" in str(errors[0])
    assert backend.phase == "closed" and len(opened) == 1 and second.configs == 0
    backend.write(2.0)                               # dropped, as on any closed backend
    assert first.commands == [0] and second.commands == []
    assert backend.diagnostics()["writes_dropped"] == 1 and backend not in serial_backend._LIVE
    with pytest.raises(DeviceError, match="before open"):
        backend.read(0.05)


def test_close_landing_inside_a_write_stays_closed():
    """write() passed its phase check, then another thread's close() released the port:
    the failed send must not leave 'disconnected', from where the next read() would
    reconnect."""
    first = ScriptedPort(_states([0]))
    second = ScriptedPort(_states([60], t0_us=60 * 20_000))
    backend, opened = _scripted_backend([first, second])
    backend.open()
    _read_n(backend, 1)
    send = backend._send_command

    def close_then_send(voltage_mv):
        backend._send_command = send
        backend.close()                              # the other thread's close() lands here
        send(voltage_mv)
    backend._send_command = close_then_send
    backend.write(1.0)
    assert backend.phase == "closed"
    with pytest.raises(DeviceError, match="before open"):
        backend.read(0.2)
    assert backend.phase == "closed" and len(opened) == 1 and second.configs == 0


def test_close_landing_during_a_reconnect_releases_the_new_port():
    """close() while read() reopens the port after an outage: the port it opened is let go
    unused, no handshake, and read() raises DeviceError."""
    first = ScriptedPort(_states([0]))
    second = ScriptedPort(_states([60], t0_us=60 * 20_000))
    backend, opened = None, []

    def factory(**kwargs):
        if opened:
            backend.close()                          # the other thread's close() lands here
        opened.append([first, second][len(opened)])
        return opened[-1]
    backend = SerialBackend(SerialConfig(port="scripted", reconnect_backoff_s=0.01),
                            serial_factory=factory)
    backend.open()
    _read_n(backend, 1)
    first.unplug()
    with pytest.raises(DeviceError, match="closed"):
        _read_n(backend, 1)
    assert backend.phase == "closed" and len(opened) == 2
    assert second.configs == 0 and second._r is None          # released, never used


def test_an_exception_escaping_read_while_stalled_commands_0_v():
    """Ctrl-C in read() during a stall: the port is still open and 0 V may go out (as
    write() allows then), so it must, over the non-zero command held before the stall."""
    port = ScriptedPort(_states([0]))
    backend, _ = _scripted_backend([port], stall_timeout_s=0.1, stall_reopen_s=5.0)
    with backend:
        _read_n(backend, 1)
        backend.write(2.0)
        assert backend.read(0.3) is None and backend.phase == "stalled"

        def interrupted(*args, **kwargs):
            raise KeyboardInterrupt
        backend._pump = interrupted
        with pytest.raises(KeyboardInterrupt):
            backend.read(0.1)
        assert port.commands == [2000, 0]
