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
