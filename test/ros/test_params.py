"""Invalid parameters at start-up: the node exits (status 2) naming the parameter and value."""
from __future__ import annotations

import pytest

CASES = [
    ("executor", "out_of_bounds:=wrap", "out_of_bounds = 'wrap'"),
    ("executor", "task.perod_s:=0.02", "unknown parameter(s) ['task.perod_s']"),
    ("bridge", "safety.max_voltage_v:=-1.0", "SafetyConfig.max_voltage_v = -1.0"),
    ("planner", "planner.horizon:=abc", "planner.horizon = 'abc': must be an integer"),
    ("planner", "delay_steps:=6", "RunConfig.delay_steps = 6: must be <= planner.horizon (5)"),
]


@pytest.mark.parametrize("node, param, message", CASES)
def test_invalid_parameter_exits_naming_it(graph, node, param, message):
    proc = graph.start(node, param)
    proc.popen.wait(timeout=120)
    assert proc.popen.returncode == 2, proc.log()[-2000:]
    assert f"{node}: invalid parameter:" in proc.log() and message in proc.log(), proc.log()


def test_a_serial_tick_other_than_the_control_period_is_refused(graph):
    proc = graph.start("bridge", "backend:=serial", "serial.period_s:=0.01")
    proc.popen.wait(timeout=120)
    assert proc.popen.returncode == 2, proc.log()[-2000:]
    assert "serial.period_s = 0.01: must equal task.period_s (0.02)" in proc.log(), proc.log()


def test_descriptions_say_what_the_nodes_do():
    """--help shows these: the bridge raises every thread (common.set_realtime, as docs/design.md
    says), and a planner without a checkpoint plans with untrained networks
    at once rather than waiting for one."""
    from rthcp_core.graph.node_params import BridgeParams, PlannerParams, describe_fields

    assert "tick thread" not in describe_fields(BridgeParams)["realtime_priority"]
    assert "threads" in describe_fields(BridgeParams)["realtime_priority"]
    checkpoint = describe_fields(PlannerParams)["checkpoint"]
    assert "wait" not in checkpoint and "untrained" in checkpoint


def test_every_safety_parameter_has_its_own_description():
    # a comment continued over two fields' lines showed as two half-sentences in --help
    from rthcp_core.config import SafetyConfig
    from rthcp_core.graph.node_params import describe_fields

    described = describe_fields(SafetyConfig)
    assert described["rotor_velocity_limit_rad_s"].startswith("|theta_dot| beyond this trips")
    assert described["pendulum_velocity_limit_rad_s"].startswith("|alpha_dot| beyond this trips")
    assert all(text.count("(") == text.count(")") for text in described.values())
    assert not described["homing_kd_v_s_per_rad"].startswith("homing_kd_v_s_per_rad (")


@pytest.mark.parametrize("node", ["bridge", "executor", "planner", "recorder", "learner"])
def test_help_lists_every_parameter_with_its_own_description(node, capsys):
    """--help prints node_params.parameter_table, the list the node declares: each parameter
    with its type, default and field comment, none with the generated "name (type)"."""
    import importlib

    module = importlib.import_module(f"rthcp_ros.{node}_node")
    assert module.main([node, "--help"]) == 0            # before rclpy.init: no ROS needed
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("  ")]
    assert len(lines) >= 5
    names = [line.split()[0] for line in lines]
    assert len(names) == len(set(names)), names
    assert "diagnostics_period_s" in names
    for line in lines:
        name, rest = line.strip().split(" ", 1)
        assert rest.startswith("(") and ", default " in rest, line
        description = rest.split("): ", 1)[1]
        assert not description.startswith(name.split(".")[-1] + " ("), line


def test_a_device_speaking_another_protocol_version_at_start_up_is_named_as_such(graph):
    """Valid parameters, but the device answers with another protocol version: status 2 with
    both versions named, reported as a device that did not start, not as a bad parameter."""
    from rthcp_core.hardware import protocol as proto
    from rthcp_core.hardware.emulator import FaultInjection, FirmwareEmulator

    emulator = FirmwareEmulator(seed=0, faults=FaultInjection())
    emulator.hello = proto.Hello(proto.PROTOCOL_VERSION + 1, emulator.hello.firmware_name,
                                 emulator.hello.firmware_version)
    emulator.start()
    try:
        proc = graph.start("bridge", "backend:=serial", f"serial.port:={emulator.port}",
                           "realtime_priority:=0")
        proc.popen.wait(timeout=120)
    finally:
        emulator.stop()
    log = proc.log()
    assert proc.popen.returncode == 2, log[-2000:]
    assert "bridge: cannot start: the device at serial.port" in log, log[-2000:]
    assert "ProtocolVersionError" in log and "invalid parameter" not in log, log[-2000:]
    assert f"version {proto.PROTOCOL_VERSION + 1}" in log, log[-2000:]
