"""rthcp_core.graph.node_params: node parameters, their validation and descriptions."""
from __future__ import annotations

import dataclasses

import pytest

from rthcp_core.config import (ConfigError, RunConfig, SafetyConfig, SerialConfig, TaskConfig,
                               from_dict, param)
from rthcp_core.graph.node_params import (BridgeParams, ExecutorParams, LearnerParams,
                                          PlannerParams, RecorderParams, describe_fields,
                                          generated_description, merge, parameter_table,
                                          require_known, unflatten)


@pytest.mark.parametrize("cls, values, name", [
    (BridgeParams, {"backend": "usb"}, "backend = 'usb'"),
    (BridgeParams, {"eval_every": -1}, "eval_every = -1"),
    (BridgeParams, {"realtime_priority": 120}, "realtime_priority = 120"),
    (ExecutorParams, {"out_of_bounds": "wrap"}, "out_of_bounds = 'wrap'"),
    (ExecutorParams, {"diagnostics_period_s": 0}, "diagnostics_period_s = 0"),
    (PlannerParams, {"calibration_plans": 1}, "calibration_plans = 1"),
    (RecorderParams, {"topics": ["furuta/joint_states"]}, "topics = "),
    (RecorderParams, {"bag_name": "a/b"}, "bag_name = 'a/b'"),
    (LearnerParams, {"nice": 30}, "nice = 30"),
    (LearnerParams, {"keep_checkpoints": 0}, "keep_checkpoints = 0"),
    (ExecutorParams, {"fallback_voltage_v": "zero"}, "fallback_voltage_v = 'zero'"),
    # the planner's mirror predicts 0 V on uncovered ticks, and a gap must leave the robot
    # at rest: another fallback is refused, not silently mispredicted
    (ExecutorParams, {"fallback_voltage_v": 1.0}, "fallback_voltage_v = 1.0: must be 0.0"),
])
def test_invalid_node_parameters_name_the_parameter_and_value(cls, values, name):
    with pytest.raises(ConfigError, match=name.replace("[", r"\[")):
        from_dict(cls, values, cls.__name__)


NODE_PARAMS = (BridgeParams, ExecutorParams, PlannerParams, RecorderParams, LearnerParams)


def test_no_node_parameter_falls_back_to_the_generated_description():
    # every node's own parameters, every RunConfig field a node can expose (all sections,
    # flattened) and the bridge's safety and serial sections: --help showed 20 of them as
    # "actor_lr (float)"
    assert describe_fields(TaskConfig)["period_s"].startswith("control period")
    assert describe_fields(BridgeParams)["backend"].startswith('"sim"')
    rows = [row for cls in NODE_PARAMS for row in parameter_table(cls())]
    rows += parameter_table(run=RunConfig(), run_sections=[f.name for f in
                                                           dataclasses.fields(RunConfig)])
    rows += parameter_table(extra_sections={"safety": SafetyConfig, "serial": SerialConfig})
    assert len(rows) > 150
    # generated_description: "<field name> (<type>)"
    generated = [row.name for row in rows
                 if row.description.startswith(row.name.split(".")[-1] + " (")]
    assert generated == []


@dataclasses.dataclass
class _Described:
    """A class with each kind of field describe_fields reads."""

    plain: int = param(1, "one line")
    listed: list[int] = param(factory=lambda: [1, 2], help="a mutable default")
    bare: str = ""                 # a comment is no description
    untold: float = dataclasses.field(default=0.5)


def test_describe_fields_reads_each_fields_help_and_generates_the_rest():
    described = describe_fields(_Described)
    assert described == {
        "plain": "one line",
        "listed": "a mutable default",
        "bare": "bare (str)",                       # generated_description("bare", str)
        "untold": "untold (float)"}
    assert _Described().listed == [1, 2] and _Described().listed is not _Described().listed
    assert generated_description("bare", str) == "bare (str)"
    assert generated_description("xs", list[int]) == "xs (list[int])"
    serial = describe_fields(SerialConfig)
    assert serial["clock_drift_ppm"].endswith("ceramic resonators (Arduino Mega, Uno) up to 5000")
    assert serial["spin_before_state_s"].endswith("0 = block in select throughout")
    assert describe_fields(RecorderParams)["topics"].startswith("topics recorded")


def test_parameter_table_lists_what_a_node_declares_in_order():
    run = from_dict(RunConfig, {"seed": 7, "task": {"period_s": 0.01}})
    rows = parameter_table(ExecutorParams(), run, ["seed", "task"], {"safety": SafetyConfig})
    names = [row.name for row in rows]
    node = [f.name for f in dataclasses.fields(ExecutorParams)]
    task = ["task." + f.name for f in dataclasses.fields(TaskConfig)]
    safety = ["safety." + f.name for f in dataclasses.fields(SafetyConfig)]
    assert names == node + ["seed"] + task + safety
    by_name = {row.name: row for row in rows}
    # defaults come from the given run config (a run_config file), types from the fields
    assert by_name["seed"].default == 7 and by_name["seed"].type_name == "int"
    assert by_name["task.period_s"].default == 0.01
    assert by_name["task.period_s"].description == describe_fields(TaskConfig)["period_s"]
    assert by_name["out_of_bounds"].group == "node" and by_name["seed"].group == "run"
    assert by_name["safety.max_voltage_v"].group == "extra"
    # mappings have no ROS type: twin.param_errors is left to the YAML file
    twin = parameter_table(run=RunConfig(), run_sections=["twin"])
    assert "twin.substeps" in {r.name for r in twin}
    assert "twin.param_errors" not in {r.name for r in twin}
    assert parameter_table(RecorderParams())[2].type_name == "list[str]"
    with pytest.raises(ValueError, match="run section 'tsak'"):
        parameter_table(run=RunConfig(), run_sections=["tsak"])


def test_descriptions_say_what_the_ros_nodes_do_with_the_parameter():
    # the learner declares the whole schedule section; six fields only the headless runner
    # reads, and max_episodes said "stop publishing" while the idle bridge publishes on
    from rthcp_core.config import ScheduleConfig
    schedule = describe_fields(ScheduleConfig)
    for name in ("stop_return", "eval_every", "eval_episodes", "final_eval_episodes",
                 "checkpoint_every", "background_eval"):
        assert "ROS: ignored" in schedule[name], (name, schedule[name])
    assert "ROS" not in schedule["learning_starts"]
    max_episodes = describe_fields(BridgeParams)["max_episodes"]
    assert "idle" in max_episodes and "stop publishing" not in max_episodes


def test_parameter_table_unflatten_merge_rebuild_the_run_config():
    run = RunConfig()
    flat = {row.name: row.default for row in
            parameter_table(run=run, run_sections=[f.name for f in dataclasses.fields(run)])}
    assert flat["task.max_voltage_v"] == 4.0 and "twin.param_errors" not in flat
    values = dict(flat)
    values["planner.horizon"] = 7
    rebuilt = from_dict(RunConfig, merge({"twin": {"param_errors": {}}}, unflatten(values)))
    assert rebuilt.planner.horizon == 7 and rebuilt.twin.param_errors == {}
    assert rebuilt.task == run.task
    require_known(["task.period_s"], flat)
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) \['task.perod_s'\]"):
        require_known(["task.perod_s"], flat)
