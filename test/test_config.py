"""Configs: YAML loading, unknown keys and invalid values refused with field and value named."""
from pathlib import Path

import numpy as np
import pytest

from rthcp_core.config import (ConfigError, PlannerConfig, RunConfig, SerialConfig, TaskConfig,
                               TwinConfig, from_dict, load_config, to_dict)

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"


@pytest.mark.parametrize("data, message", [
    ({"task": {"period_s": 0}}, "TaskConfig.period_s = 0"),
    ({"task": {"period_s": -0.02}}, "TaskConfig.period_s = -0.02"),
    ({"planner": {"horizon": 0}}, "PlannerConfig.horizon = 0"),
    ({"planner": {"elites": 600}}, "PlannerConfig.elites = 600: must be <= population (500)"),
    ({"planner": {"policy_samples": 501}}, "PlannerConfig.policy_samples = 501"),
    ({"planner": {"horizn": 5}}, "unknown key(s) ['horizn']"),
    ({"colour": "red"}, "unknown key(s) ['colour']"),
    ({"planner": {"horizon": "five"}}, "RunConfig.planner.horizon = 'five': must be an integer"),
    ({"planner": {"warm_start": 1}}, "must be true or false"),
    ({"schedule": {"background_eval": "yes"}}, "background_eval = 'yes'"),
    ({"algorithm": "ppo"}, "RunConfig.algorithm = 'ppo'"),
    # TD3 decides one action at a time: with d = 2 every other tick played 0 V
    ({"algorithm": "td3", "delay_steps": 2}, "RunConfig.delay_steps = 2: must be 0 (calibrate) or 1"),
    ({"delay_steps": 6}, "RunConfig.delay_steps = 6: must be <= planner.horizon (5)"),
    ({"twin": {"param_errors": {"mass": 1.1}}}, "TwinConfig.param_errors = 'mass'"),
    ({"td3": {"gamma": 1.5}}, "TD3Config.gamma = 1.5"),
    ({"model": {"kind": "ensemble"}}, "ModelConfig.kind = 'ensemble'"),
    # "steps to threshold" would silently never be reached
    ({"task": {"success_return": float("nan")}}, "TaskConfig.success_return = nan"),
    ({"task": {"success_return": float("-inf")}}, "TaskConfig.success_return = -inf"),
    ({"task": {"velocity_estimate": "kalman"}}, "TaskConfig.velocity_estimate = 'kalman'"),
    # the planner's bootstrap must complete the sum the critics were trained on
    ({"td3": {"gamma": 0.5}}, "PlannerConfig.gamma = 0.99: must equal td3.gamma (0.5)"),
])
def test_invalid_values_are_refused_naming_field_and_value(data, message):
    with pytest.raises(ConfigError) as info:
        from_dict(RunConfig, data)
    assert message in str(info.value)


def test_yaml_round_trip(tmp_path):
    import yaml
    config = RunConfig(seed=3, planner=PlannerConfig(horizon=7), twin=TwinConfig.ideal())
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(to_dict(config)))
    assert load_config(path) == config


def test_missing_and_malformed_files_are_named(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("planner: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


def test_a_key_given_twice_is_refused_not_last_one_wins(tmp_path):
    doubled = tmp_path / "doubled.yaml"
    doubled.write_text("planner:\n  elites: 10\n  horizon: 5\n  elites: 12\n")
    with pytest.raises(ConfigError, match="key 'elites' given twice"):
        load_config(doubled)


def test_shipped_training_config_lists_every_default():
    """config/train.yaml is the defaults written out: a new field must appear there too."""
    import yaml
    assert load_config(CONFIG_DIR / "train.yaml") == RunConfig()
    assert yaml.safe_load((CONFIG_DIR / "train.yaml").read_text()) == to_dict(RunConfig())


def test_ints_are_accepted_for_floats():
    assert from_dict(TaskConfig, {"max_voltage_v": 4}).max_voltage_v == 4.0


@pytest.mark.parametrize("build, message", [
    # built in code, not from YAML: range(2.5) would fail deep inside the twin instead
    (lambda: TwinConfig(substeps=2.5), "TwinConfig.substeps = 2.5: must be an integer > 0"),
    (lambda: TwinConfig(substeps=2.0), "TwinConfig.substeps = 2.0: must be an integer > 0"),
    (lambda: RunConfig(seed=1.5), "RunConfig.seed = 1.5: must be an integer >= 0"),
    (lambda: TwinConfig(encoder_counts=True), "TwinConfig.encoder_counts = True: must be an "
                                              "integer >= 0"),
    (lambda: TaskConfig(period_s=True), "TaskConfig.period_s = True: must be a finite number"),
    (lambda: SerialConfig(reconnect_backoff_s=1.0, reconnect_backoff_max_s=0.1),
     "SerialConfig.reconnect_backoff_max_s = 0.1: must be >= reconnect_backoff_s (1.0)"),
])
def test_configs_built_in_code_are_checked_like_loaded_ones(build, message):
    with pytest.raises(ConfigError) as info:
        build()
    assert message in str(info.value)


def test_int_fields_take_any_integer_and_the_yaml_messages_stay():
    assert TwinConfig(substeps=np.int64(3)).substeps == 3
    assert SerialConfig(reconnect_backoff_s=0.5, reconnect_backoff_max_s=0.5)
    # from_dict refuses a float or a bool for an int before the dataclass's own check
    with pytest.raises(ConfigError, match=r"RunConfig.twin.substeps = 2.5: must be an integer$"):
        from_dict(RunConfig, {"twin": {"substeps": 2.5}})
    with pytest.raises(ConfigError, match=r"RunConfig.seed = True: must be an integer$"):
        from_dict(RunConfig, {"seed": True})
    with pytest.raises(ConfigError, match=r"RunConfig.task.period_s = True: must be a number$"):
        from_dict(RunConfig, {"task": {"period_s": True}})


@pytest.mark.parametrize("write, message", [
    (lambda p: p.mkdir(), r"config file '.*run': cannot be read \(Is a directory\)"),
    (lambda p: p.write_bytes(b"\xff\xfe: 1\n"),
     r"config file '.*run': not UTF-8 text \(byte 0: invalid start byte\)"),
    (lambda p: p.write_text("on: 1\nfoo: 2\n"),      # YAML 1.1: 'on' is the bool True
     r"RunConfig: unknown key\(s\) \['foo', True\]"),
    (lambda p: p.write_text("task:\n  period_s: " + "9" * 400 + "\n"),
     r"RunConfig.task.period_s = 999999999999\.\.\. \(400 digits\): beyond the range"),
    (lambda p: p.write_text("seed: " + "9" * 30 + "\n"),
     r"RunConfig.seed = 999999999999\.\.\. \(30 digits\): beyond the 64-bit"),
    (lambda p: p.write_text("seed: " + "9" * 5000 + "\n"),    # more digits than int() takes
     r"config file '.*run': a value cannot be read"),
])
def test_unreadable_config_files_are_config_errors_naming_the_file_or_key(tmp_path, write,
                                                                          message):
    """These ended in IsADirectoryError, UnicodeDecodeError, TypeError (sorting mixed keys)
    and OverflowError tracebacks: a node exited 1 instead of 2 'invalid parameter'."""
    path = tmp_path / "run"
    write(path)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_an_empty_list_parameter_is_named_as_empty_not_as_none():
    """A ROS parameter given as [] has no element type and arrives as None: the message
    read 'td3.hidden_sizes = None', not what was given."""
    with pytest.raises(ConfigError, match=r"RunConfig.td3.hidden_sizes is empty or unset "
                                          r"\(None; a ROS parameter given as \[\] arrives so\)"):
        from_dict(RunConfig, {"td3": {"hidden_sizes": None}})
