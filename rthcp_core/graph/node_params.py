"""The nodes' parameters: one dataclass per node, and the table that backs both the
parameter declaration and ``--help`` (descriptions are the fields' ``help``)."""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from rthcp_core.config import ConfigError, _positive, _require, param
from rthcp_core.topics import MESSAGE_TYPES


def _check_realtime_priority(priority: int) -> None:
    """SCHED_FIFO priorities run from 1 to 99; 0 keeps the normal scheduler."""
    _require(0 <= priority <= 99, "realtime_priority", priority, "must lie in [0, 99]")


@dataclass
class BridgeParams:
    """The bridge node: the robot (or its twin) behind /furuta/joint_states and /furuta/command."""

    backend: str = param("sim", '"sim": the twin on a wall-clock timer; "serial": robot')
    run_config: str = param("", 'RunConfig YAML shared by the nodes ("" = defaults)')
    auto_reset: bool = param(True, "start the next episode by itself when one ends")
    max_episodes: int = param(0, "idle after this many episodes; states go on (0 = never)")
    eval_every: int = param(5, "every N-th episode is a noise-free evaluation (0 never)")
    realtime_priority: int = param(0, "SCHED_FIFO priority of the node's threads (0 = normal)")
    wait_for_subscribers: int = param(0, "hold the first tick until joint states have this many")
    diagnostics_period_s: float = param(1.0, "/diagnostics publication period")

    def __post_init__(self) -> None:
        _require(self.wait_for_subscribers >= 0, "wait_for_subscribers",
                 self.wait_for_subscribers, "must be >= 0")
        _require(self.backend in ("sim", "serial"), "backend", self.backend,
                 "must be 'sim' or 'serial'")
        _require(self.max_episodes >= 0, "max_episodes", self.max_episodes, "must be >= 0")
        _require(self.eval_every >= 0, "eval_every", self.eval_every, "must be >= 0")
        _check_realtime_priority(self.realtime_priority)
        _positive(self, "diagnostics_period_s", prefix="")


@dataclass
class ExecutorParams:
    """The executor node: plays one buffered action per joint state."""

    run_config: str = param("", "RunConfig YAML (task.period_s, task.max_voltage_v)")
    out_of_bounds: str = param("clamp", 'plan efforts beyond V_max: "clamp" (count) | "refuse"')
    fallback_voltage_v: float = param(0.0, "sent on a tick no plan covers (a gap); only 0 V")
    realtime_priority: int = param(0, "SCHED_FIFO priority of the node's threads (0 = normal)")
    diagnostics_period_s: float = param(1.0, "/diagnostics publication period")

    def __post_init__(self) -> None:
        _check_realtime_priority(self.realtime_priority)
        _require(self.out_of_bounds in ("clamp", "refuse"), "out_of_bounds", self.out_of_bounds,
                 "must be 'clamp' or 'refuse'")
        # a gap (a dead planner) must leave the robot at rest, and the planner's mirror
        # predicts 0 V on uncovered ticks
        _require(self.fallback_voltage_v == 0.0, "fallback_voltage_v",
                 self.fallback_voltage_v, "must be 0.0: a tick no plan covers plays 0 V")
        _positive(self, "diagnostics_period_s", prefix="")


@dataclass
class PlannerParams:
    """The planner node: d-step MPC on every d-th joint state, one inference at a time."""

    run_config: str = param("", "RunConfig YAML (algorithm, d, planner, model, td3)")
    checkpoint: str = param("", 'start weights ("" = untrained until /rthcp/checkpoint)')
    calibration_plans: int = param(50, "plans timed at start-up when delay_steps is 0")
    calibration_margin: float = param(1.5,
                                      "d = H_e,min(margin * T_i p99): the live graph is busier")
    explore_without_episode: bool = param(True, "before any episode record: training (noise on)")
    realtime_priority: int = param(0, "SCHED_FIFO priority of the node's threads (0 = normal)")
    diagnostics_period_s: float = param(1.0, "/diagnostics publication period")

    def __post_init__(self) -> None:
        _check_realtime_priority(self.realtime_priority)
        _require(self.calibration_plans >= 5, "calibration_plans", self.calibration_plans,
                 "must be >= 5")
        _require(isinstance(self.calibration_margin, (int, float))
                 and 1.0 <= self.calibration_margin <= 10.0, "calibration_margin",
                 self.calibration_margin, "must lie in [1, 10]")
        _positive(self, "diagnostics_period_s", prefix="")


@dataclass
class RecorderParams:
    """The recorder node: raw messages into a rosbag2 mcap bag."""

    output: str = param("runs/bags", "parent directory; each run records output/<bag_name>")
    bag_name: str = param("", '"" = rthcp_<YYYYmmdd_HHMMSS>')
    topics: list[str] = param(
        factory=lambda: list(MESSAGE_TYPES),
        help="topics recorded: the graph's at once, others once they have a publisher")
    max_bag_duration_s: float = param(30.0, "close a split after this long (0 = never)")
    split_on_episode: bool = param(True, "also split just before each episode start record")
    chunk_duration_s: float = param(1.0, "a crash loses at most about this much data")
    diagnostics_period_s: float = param(1.0, "/diagnostics publication period")

    def __post_init__(self) -> None:
        _require(len(self.topics) > 0 and all(t.startswith("/") for t in self.topics),
                 "topics", self.topics, "must be a non-empty list of absolute topic names")
        _require(self.max_bag_duration_s >= 0, "max_bag_duration_s", self.max_bag_duration_s,
                 "must be >= 0")
        _positive(self, "chunk_duration_s", "diagnostics_period_s", prefix="")
        _require("/" not in self.bag_name, "bag_name", self.bag_name, "must be a plain name")


@dataclass
class LearnerParams:
    """The learner node: bags in, checkpoints out."""

    run_config: str = param("", "RunConfig YAML (model, td3, schedule)")
    bag_dir: str = param("runs/bags", "a bag directory, or a directory of bag directories")
    checkpoint_dir: str = param("runs/checkpoints", "where checkpoints are written (atomically)")
    poll_period_s: float = param(1.0, "how often the bag directory is scanned")
    stale_split_s: float = param(10.0, "an unfinished split untouched this long counts (crash)")
    announce_period_s: float = param(10.0, "at most one new checkpoint per this long")
    keep_checkpoints: int = param(5, "older checkpoint files are deleted")
    nice: int = param(10, "added niceness: the planner and bridge come first")
    diagnostics_period_s: float = param(1.0, "/diagnostics publication period")

    def __post_init__(self) -> None:
        _positive(self, "poll_period_s", "stale_split_s", "announce_period_s",
                  "diagnostics_period_s", prefix="")
        _require(self.keep_checkpoints >= 1, "keep_checkpoints", self.keep_checkpoints,
                 "must be >= 1")
        _require(0 <= self.nice <= 19, "nice", self.nice, "must lie in [0, 19]")
        _require(bool(self.bag_dir), "bag_dir", self.bag_dir, "must name a directory")
        _require(bool(self.checkpoint_dir), "checkpoint_dir", self.checkpoint_dir,
                 "must name a directory")


def describe_fields(cls: type) -> dict[str, str]:
    """Field name -> its description: the ``help`` of its ``config.param`` field, or
    ``generated_description`` for a field declared without one (which the tests refuse for
    every node parameter)."""
    hints = typing.get_type_hints(cls)
    return {f.name: f.metadata.get("help") or generated_description(f.name, hints[f.name])
            for f in dataclasses.fields(cls)}


def type_name(hint: Any) -> str:
    """An annotation as written: ``float``, ``list[str]``."""
    return str(hint) if typing.get_origin(hint) else getattr(hint, "__name__", str(hint))


def generated_description(name: str, hint: Any) -> str:
    """The description of a field that has no comment: ``"<name> (<type>)"``."""
    return f"{name} ({type_name(hint)})"


@dataclass(frozen=True)
class NodeParameter:
    """One ROS parameter of a node: what it declares, and what ``--help`` lists."""

    name: str            # dotted: "diagnostics_period_s", "task.period_s", "safety.max_voltage_v"
    default: Any
    type_name: str       # the field's annotation: "float", "list[str]"
    description: str     # the field's help (describe_fields)
    group: str           # "node": its Params; "run": a RunConfig field; "extra": extra_sections


def _field_parameters(config: Any, prefix: str, group: str,
                      only: str | None = None) -> list[NodeParameter]:
    """The ROS-expressible fields of a dataclass tree (``only``: of that one field);
    mappings (``twin.param_errors``) have no ROS type and are left to the run_config YAML."""
    descriptions = describe_fields(type(config))
    hints = typing.get_type_hints(type(config))
    rows: list[NodeParameter] = []
    for f in dataclasses.fields(config):
        if only is not None and f.name != only:
            continue
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            rows += _field_parameters(value, f"{prefix}{f.name}.", group)
        elif not isinstance(value, dict):
            rows.append(NodeParameter(prefix + f.name, value, type_name(hints[f.name]),
                                      descriptions[f.name], group))
    return rows


def parameter_table(params: Any = None, run: Any = None, run_sections: Sequence[str] = (),
                    extra_sections: Mapping[str, Any] | None = None) -> list[NodeParameter]:
    """Every parameter a node declares, in declaration order: the fields of ``params`` (its
    ``<Node>Params`` instance), the ``run_sections`` of RunConfig ``run`` (a scalar field
    like ``seed`` or a whole section like ``task``; ``run``'s values are the defaults) and
    each extra section (``{"safety": SafetyConfig}``: a dataclass, or an instance of one).
    ``rthcp_ros.common`` declares these and prints them for ``--help``: one list for both.
    """
    rows = [] if params is None else _field_parameters(params, "", "node")
    if run_sections:
        known = {f.name for f in dataclasses.fields(run)}
        for section in run_sections:
            if section not in known:
                raise ValueError(f"run section {section!r}: not a field of "
                                 f"{type(run).__name__} ({sorted(known)})")
            rows += _field_parameters(run, "", "run", only=section)
    for section, extra in (extra_sections or {}).items():
        rows += _field_parameters(extra() if isinstance(extra, type) else extra,
                                  section + ".", "extra")
    return rows


def unflatten(values: Mapping[str, Any]) -> dict[str, Any]:
    """Dotted parameter names -> the nested dict ``from_dict`` takes:
    {'task.period_s': x} -> {'task': {'period_s': x}}."""
    nested: dict[str, Any] = {}
    for name, value in values.items():
        parts = name.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return nested


def merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge (override wins), for a RunConfig file + parameter overrides."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def require_known(names: Iterable[str], known: Iterable[str]) -> None:
    """Refuse a parameter the node does not declare (a typo would otherwise be ignored)."""
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ConfigError(f"unknown parameter(s) {unknown}; this node declares "
                          f"{sorted(known)}")
