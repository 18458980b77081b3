"""The bridge with ``backend: serial`` as a real process, against the firmware emulator on a
pty (in this process, so the test can see the emulated amplifier and inject faults).

One run covers what the serial bridge promises: joint states stamped with the device's clock, one per
device tick; commands applied by the device; /diagnostics reporting sequence gaps and an
unplug; 0 V commanded when the node shuts down. The assertions are on sequence numbers,
counters and voltages, never on how fast anything was.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from rthcp_core.hardware.emulator import FaultInjection, FirmwareEmulator
from rthcp_core.system.sensing import Encoder

VOLTS = 0.4                # small enough that the rotor settles well inside its limit


def _align(received, state_log, window):
    """The seq of the State behind received[-window], found by matching positions exactly."""
    encoder = Encoder(2048, 1)
    positions = np.array([r[1] for r in received[-window:]])
    matches = []
    for seq in sorted(state_log):
        run = [state_log.get(seq + k) for k in range(window)]
        if None in run:
            continue
        angles = np.array([(encoder.to_radians(s.rotor_counts),
                            encoder.to_radians(s.pendulum_counts)) for s in run])
        if np.array_equal(angles, positions):
            matches.append(seq)
    return matches


def test_bridge_serial_end_to_end(graph, probe):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from rthcp_ros import common

    received: list[tuple[int, tuple[float, float], float]] = []   # (stamp ns, position, effort)
    respond = threading.Event()
    command_pub = probe.node.create_publisher(Float64MultiArray, common.COMMAND,
                                              common.COMMAND_QOS)

    def on_state(msg):
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        received.append((stamp, (msg.position[0], msg.position[1]), msg.effort[0]))
        if respond.is_set():                       # one command per state, as the executor
            command_pub.publish(Float64MultiArray(data=[VOLTS]))

    probe.node.create_subscription(JointState, common.JOINT_STATES, on_state,
                                   common.JOINT_STATES_QOS)
    emulator = FirmwareEmulator(seed=0, faults=FaultInjection(), record_send_times=True).start()
    try:
        bridge = graph.start(
            "bridge", "backend:=serial", f"serial.port:={emulator.port}",
            "serial.watchdog_ms:=5000",            # a 0 V output can only be a command
            "serial.reconnect_backoff_max_s:=0.2", "safety.command_timeout_ticks:=1000",
            "task.episode_steps:=5000", "realtime_priority:=0", "diagnostics_period_s:=0.25",
            "wait_for_subscribers:=1")
        assert graph.wait_log("bridge", "bridge ready", 60), bridge.log()[-3000:]

        # homing first (the robot cannot teleport), then an episode that takes commands
        assert probe.wait_for(lambda: probe.diag("bridge", "phase") == "episode", 30, graph), \
            (probe.diagnostics.get("bridge"), bridge.log()[-2000:])
        respond.set()
        assert probe.wait_for(lambda: emulator.output_voltage_v == VOLTS, 10, graph)
        assert probe.wait_for(lambda: any(e == VOLTS for _, _, e in received[-10:]), 5, graph)
        time.sleep(1.0)                            # the rotor moves: positions are unique

        # one joint state per device tick, stamped with the device's clock: the stamps step
        # exactly as the device time does (up to DeviceClock's 200 ppm drift allowance and
        # the rare step down when a less delayed State arrives), not as arrivals jitter. The
        # allowance scales with each step of device time, which is longer than 20 ms when the
        # emulator's thread was descheduled (as on a loaded CI machine)
        window = 40
        snapshot = list(received)
        log = dict(emulator.state_log)
        matches = _align(snapshot, log, window)
        assert len(matches) == 1, (len(matches), snapshot[-window:])
        seqs = range(matches[0], matches[0] + window)
        device_ns = np.array([log[s].device_time_us * 1000 for s in seqs], dtype=np.int64)
        stamps = np.array([r[0] for r in snapshot[-window:]], dtype=np.int64)
        excess_ns = np.diff(stamps) - np.diff(device_ns)
        allowed_ns = 200e-6 * np.diff(device_ns) + 100          # + truncation to whole ns
        assert np.all(excess_ns <= allowed_ns), (excess_ns, np.diff(device_ns))
        assert np.median(np.abs(excess_ns)) <= 5_000, excess_ns
        assert abs(np.median(np.diff(device_ns)) - 20_000_000) < 1_000_000   # 50 Hz device
        assert all(log[s].applied_voltage_mv == 1000 * VOLTS for s in seqs[1:])

        # dropped frames: sequence gaps and missed ticks in /diagnostics
        assert probe.diag("bridge", "serial_seq_gaps") == 0
        emulator.faults.drop_probability = 0.3
        assert probe.wait_for(lambda: (probe.diag("bridge", "serial_seq_gaps") or 0) >= 3, 10,
                              graph), probe.diagnostics.get("bridge")
        emulator.faults.drop_probability = 0.0
        assert probe.diag("bridge", "serial_missed_ticks") >= probe.diag("bridge",
                                                                          "serial_seq_gaps")

        # unplugged for 0.6 s: an outage, reported while it lasts and counted once recovered
        ticks_before = probe.diag("bridge", "ticks")
        emulator.disconnect(0.6)
        assert probe.wait_for(lambda: probe.diag("bridge", "serial_connected") is False,
                              5, graph), probe.diagnostics.get("bridge")
        assert probe.wait_for(lambda: probe.diag("bridge", "serial_reconnects") == 1
                              and probe.diag("bridge", "ticks") > ticks_before + 10, 10, graph), \
            probe.diagnostics.get("bridge")
        diag = probe.diagnostics["bridge"]
        assert diag["serial_outages"] == 1 and diag["serial_outage_s_total"] > 0.3, diag
        assert diag["serial_outage_missed_ticks"] >= 20 and diag["serial_outage_cause"], diag
        assert diag["serial_connected"] is True and diag["serial_parser_errors"] == 0, diag
        # the counters SerialBackend.diagnostics() has beside those: all on /diagnostics
        assert diag["serial_reconnect_attempts"] >= diag["serial_reconnects"], diag
        assert diag["serial_commands"] > 0 and diag["serial_unexpected_messages"] == 0, diag
        assert diag["serial_states_before_handshake"] >= 0, diag

        # commands flow again after the replug; then they stop with VOLTS held ...
        assert probe.wait_for(lambda: emulator.output_voltage_v == VOLTS
                              and probe.diag("bridge", "phase") == "episode", 10, graph)
        respond.clear()
        time.sleep(0.3)
        assert emulator.output_voltage_v == VOLTS      # held: the timeout is 1000 ticks
        # ... and the node's shutdown commands 0 V (the 5 s watchdog has not tripped)
        summary = graph.stop("bridge")
        assert probe.wait_for(lambda: emulator.output_voltage_v == 0.0, 2)
        assert not emulator.watchdog_tripped
    finally:
        emulator.stop()
    assert summary["serial_missed_ticks"] >= summary["serial_outage_missed_ticks"] >= 20
    # each State received is published once, except those still queued when the node stopped
    # and those read before the first tick, while it waited for its subscriber
    assert summary["ticks"] + summary["serial_pending"] + summary["states_dropped_waiting"] \
        == summary["serial_states"], summary
    assert summary["states_dropped_waiting"] > 0, summary
    assert summary["serial_states"] > 100 and summary["safety_tripped"] == "none", summary
    assert summary["serial_polled_reads"] > 0, summary   # config/bridge.yaml polls 1 ms


def test_bridge_serial_fatal_device_error_ends_the_node(graph, probe):
    """Reflashed while unplugged: after the replug the firmware speaks another protocol
    version, a DeviceError no retry can fix. The tick thread dies; the node must not linger
    with a dead loop: 0 V, the error in its log, exit status 1 (common.EXIT_WORKER_FAILED)."""
    from rthcp_core.hardware import protocol as proto
    from rthcp_ros import common

    emulator = FirmwareEmulator(seed=0, faults=FaultInjection()).start()
    try:
        bridge = graph.start(
            "bridge", "backend:=serial", f"serial.port:={emulator.port}",
            "serial.reconnect_backoff_max_s:=0.2", "realtime_priority:=0",
            "diagnostics_period_s:=0.25")
        assert graph.wait_log("bridge", "bridge ready", 60), bridge.log()[-3000:]
        assert probe.wait_for(lambda: probe.diag("bridge", "serial_connected") is True, 30,
                              graph), (probe.diagnostics.get("bridge"), bridge.log()[-2000:])
        hello = emulator.hello
        emulator.hello = proto.Hello(proto.PROTOCOL_VERSION + 1, hello.firmware_name,
                                     hello.firmware_version)
        emulator.disconnect(0.3)
        bridge.popen.wait(timeout=30)
        assert bridge.popen.returncode == common.EXIT_WORKER_FAILED, bridge.log()[-3000:]
        assert emulator.output_voltage_v == 0.0
    finally:
        emulator.stop()
    log = bridge.log()
    assert "bridge-tick thread failed: ProtocolVersionError" in log, log[-3000:]
    assert "bridge: ending with status 1" in log, log[-3000:]
    summary = graph.stop("bridge")          # already ended: reads its SUMMARY line
    assert summary["tick_error"].startswith("ProtocolVersionError"), summary
