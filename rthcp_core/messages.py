"""The contents of the graph's messages, checked: joint states, stamps and plans.

The nodes in ``rthcp_ros`` only move messages; the rules for what a message may hold live
here, so a unit test reaches them without a DDS graph:

* ``joint_state_sample`` turns the fields of a ``sensor_msgs/JointState`` into a state,
  refusing wrong names, wrong lengths, non-finite and impossible values with the field named;
* ``plan_points`` / ``check_plan`` are the two ends of ``/rthcp/plan`` (a
  ``trajectory_msgs/JointTrajectory`` of voltages at ``time_from_start = (d + j) * dt``);
* ``EpisodeEvent`` is one /rthcp/episode record (JSON in a ``std_msgs/String``);
  ``checkpoint_announcement_path`` reads a /rthcp/checkpoint one.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from rthcp_core.config import SafetyConfig
from rthcp_core.validation import InvalidInput

JOINT_NAMES = ("rotor", "pendulum")
NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------- joint states

@dataclass(frozen=True)
class JointSample:
    """One validated JointState: s = (theta, alpha, theta_dot, alpha_dot) at ``stamp_ns``."""

    stamp_ns: int
    state: np.ndarray                 # [4] rad, rad, rad/s, rad/s
    applied_voltage_v: float | None   # rotor effort: voltage applied during the previous tick


def _field_array(field_name: str, values: Any, count: int, allow_empty: bool) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInput(f"JointState.{field_name} = {values!r}: not numbers") from None
    if allow_empty and array.size == 0:
        return array
    if array.size != count:
        raise InvalidInput(f"JointState.{field_name} has {array.size} entries: expected {count} "
                           f"(one per name)")
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise InvalidInput(f"JointState.{field_name}[{int(bad[0])}] = {float(array[bad[0]])!r}: "
                           "must be finite")
    return array


_SAFETY_DEFAULTS = SafetyConfig()
#: |value| beyond these is no measurement of this pendulum: 10x the bridge's trip limits
#: (SafetyConfig: 30 and 50 rad/s, 4 V) and a thousand turns of either angle (unwrapped).
#: A corrupt or foreign message that passes as finite float64 (1e20 or 1e39 rad/s) is
#: refused here, one sample, instead of turning the float32 model fit NaN or inf later.
#: In state order (theta, alpha, theta_dot, alpha_dot): one comparison per message.
STATE_BOUNDS = np.array([2000 * math.pi, 2000 * math.pi,
                         10 * _SAFETY_DEFAULTS.rotor_velocity_limit_rad_s,
                         10 * _SAFETY_DEFAULTS.pendulum_velocity_limit_rad_s])
EFFORT_BOUND_V = 10 * _SAFETY_DEFAULTS.max_voltage_v
_STATE_FIELDS = (("position", "rotor"), ("position", "pendulum"),
                 ("velocity", "rotor"), ("velocity", "pendulum"))


def _beyond(field_name: str, joint: str, value: float, bound: float) -> InvalidInput:
    return InvalidInput(f"JointState.{field_name} of {joint!r} = {value!r}: beyond "
                        f"+-{bound:g}, no measurement of this pendulum")


def joint_state_sample(stamp_ns: int, names: Sequence[str], position: Any, velocity: Any,
                       effort: Any = ()) -> JointSample:
    """Validate a JointState's fields; names may come in any order, but exactly rotor, pendulum.

    ``effort`` may be empty (a publisher that does not report voltages); then
    ``applied_voltage_v`` is None and the learner cannot use the sample as an action.
    Values beyond ``STATE_BOUNDS`` / ``EFFORT_BOUND_V`` (no measurement of this pendulum)
    are refused.
    """
    names = [str(n) for n in names]
    if sorted(names) != sorted(JOINT_NAMES):
        raise InvalidInput(f"JointState.name = {names!r}: expected exactly {list(JOINT_NAMES)}")
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)) or stamp_ns <= 0:
        raise InvalidInput(f"JointState.header.stamp = {stamp_ns!r} ns: must be a positive time")
    pos = _field_array("position", position, 2, allow_empty=False)
    vel = _field_array("velocity", velocity, 2, allow_empty=False)
    eff = _field_array("effort", effort, 2, allow_empty=True)
    order = [names.index(n) for n in JOINT_NAMES]
    state = np.array([pos[order[0]], pos[order[1]], vel[order[0]], vel[order[1]]])
    voltage = float(eff[order[0]]) if eff.size else None
    beyond = np.flatnonzero(np.abs(state) > STATE_BOUNDS)
    if beyond.size:
        i = int(beyond[0])
        raise _beyond(*_STATE_FIELDS[i], float(state[i]), float(STATE_BOUNDS[i]))
    if voltage is not None and abs(voltage) > EFFORT_BOUND_V:
        raise _beyond("effort", "rotor", voltage, EFFORT_BOUND_V)
    return JointSample(int(stamp_ns), state, voltage)


def joint_state_fields(state: Sequence[float], applied_voltage_v: float
                       ) -> tuple[list[str], list[float], list[float], list[float]]:
    """(name, position, velocity, effort) the bridge publishes for state s; pendulum effort 0."""
    s = [float(x) for x in state]
    return list(JOINT_NAMES), [s[0], s[1]], [s[2], s[3]], [float(applied_voltage_v), 0.0]


def stamp_to_ns(sec: int, nanosec: int) -> int:
    return int(sec) * NS_PER_S + int(nanosec)


def ns_to_stamp(stamp_ns: int) -> tuple[int, int]:
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    return sec, nanosec


# --------------------------------------------------------------------------- plans

@dataclass(frozen=True)
class CheckedPlan:
    """A plan accepted by ``check_plan``: normalised actions for consecutive ticks."""

    offset_ticks: int          # actions[0] is for tick (tick of header.stamp) + offset_ticks
    actions: np.ndarray        # normalised, within [-1, 1]
    clamped: int               # efforts that were outside +-max_voltage_v and were clamped


def plan_points(actions: Sequence[float], delay_steps: int, period_s: float,
                max_voltage_v: float) -> list[tuple[float, float]]:
    """(time_from_start_s, effort_v) of each point of a plan decided at tick k.

    actions[j] is for tick k + d + j, so it is due (d + j) * dt after the state's stamp.
    """
    values = np.asarray(actions, dtype=float).reshape(-1)
    if values.size == 0:
        raise InvalidInput("plan has no actions")
    if not np.isfinite(values).all():
        raise InvalidInput(f"plan actions contain non-finite values: {values.tolist()}")
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, int) or delay_steps < 0:
        raise InvalidInput(f"delay_steps = {delay_steps!r}: must be an integer >= 0")
    return [((delay_steps + j) * period_s, float(max_voltage_v * a))
            for j, a in enumerate(values)]


def check_plan(times_from_start_s: Sequence[float], efforts: Sequence[Sequence[float]],
               period_s: float, max_voltage_v: float, out_of_bounds: str = "clamp"
               ) -> CheckedPlan:
    """Validate a received JointTrajectory (times of its points, their effort arrays).

    Refused (InvalidInput): no points; an effort that is not exactly one finite value;
    ``time_from_start`` negative, not increasing, off the tick grid or skipping a tick (the
    buffer stores one action per consecutive tick). An effort beyond +-max_voltage_v is clamped
    and counted, or refused when ``out_of_bounds == "refuse"``.
    """
    if out_of_bounds not in ("clamp", "refuse"):
        raise InvalidInput(f"out_of_bounds = {out_of_bounds!r}: must be 'clamp' or 'refuse'")
    times = [float(t) for t in times_from_start_s]
    if len(times) == 0:
        raise InvalidInput("plan has no points")
    if len(efforts) != len(times):
        raise InvalidInput(f"plan has {len(times)} times but {len(efforts)} efforts")
    tolerance = 0.25 * period_s
    ticks = []
    for j, t in enumerate(times):
        if not math.isfinite(t) or t < -tolerance:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: must be finite and >= 0")
        tick = round(t / period_s)
        if abs(t - tick * period_s) > tolerance:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: not on the "
                               f"{period_s} s tick grid")
        if j and t <= times[j - 1]:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: not increasing "
                               f"(points[{j - 1}] is at {times[j - 1]!r} s)")
        if j and tick != ticks[-1] + 1:
            raise InvalidInput(f"points[{j}].time_from_start = {t!r} s: skips ticks after "
                               f"{times[j - 1]!r} s (points must be one period apart)")
        ticks.append(tick)
    volts = np.empty(len(times))
    for j, effort in enumerate(efforts):
        values = list(effort)
        if len(values) != 1:
            raise InvalidInput(f"points[{j}].effort has {len(values)} values: expected 1 (V)")
        volts[j] = float(values[0])
        if not math.isfinite(volts[j]):
            raise InvalidInput(f"points[{j}].effort[0] = {float(volts[j])!r}: must be finite")
    outside = np.abs(volts) > max_voltage_v
    if outside.any():
        j = int(np.flatnonzero(outside)[0])
        if out_of_bounds == "refuse":
            raise InvalidInput(f"points[{j}].effort[0] = {float(volts[j])!r} V: outside "
                               f"+-{max_voltage_v} V")
    actions = np.clip(volts / max_voltage_v, -1.0, 1.0)
    return CheckedPlan(offset_ticks=int(ticks[0]), actions=actions,
                       clamped=int(outside.sum()))


# --------------------------------------------------------------------------- episode records

EPISODE_EVENTS = ("start", "end")
MAX_JSON_CHARS = 65_536       # a record is ~130 characters, an announcement a path and two ints
INT64_MAX = 2 ** 63 - 1       # stamps, ticks and episode numbers are int64 everywhere else


def parse_json_object(what: str, text: Any, max_chars: int = MAX_JSON_CHARS) -> dict:
    """``text`` (a std_msgs/String's data) as a JSON object, or InvalidInput naming ``what``
    and the problem. Every failure is InvalidInput, RecursionError (deep nesting) included:
    a node's callback catches only that, and anything else escaping it ends the node. Text
    over ``max_chars`` (64 Ki characters by default, some 500 times a record) is refused
    unparsed."""
    if not isinstance(text, (str, bytes, bytearray)):
        raise InvalidInput(f"{what} is not JSON: a {type(text).__name__}, not a string")
    if len(text) > max_chars:
        raise InvalidInput(f"{what} is too long: {len(text)} characters (at most {max_chars}): "
                           f"{text!r:.80}")
    try:
        obj = json.loads(text)
    except RecursionError:
        raise InvalidInput(f"{what} is nested too deeply to parse: {text!r:.80}") from None
    except (TypeError, ValueError) as err:      # JSONDecodeError, UnicodeDecodeError
        raise InvalidInput(f"{what} is not JSON ({err}): {text!r:.200}") from None
    if not isinstance(obj, dict):
        raise InvalidInput(f"{what} must be a JSON object, got {text!r:.200}")
    return obj


def checkpoint_announcement_path(text: Any) -> str:
    """The checkpoint path in a /rthcp/checkpoint announcement (the learner's
    ``{"path": ..., "version": ..., "step": ...}``), or InvalidInput."""
    obj = parse_json_object("checkpoint announcement", text)
    if "path" not in obj:
        raise InvalidInput(f"checkpoint announcement lacks 'path': {text!r:.200}")
    path = obj["path"]
    if not isinstance(path, str) or not path:
        raise InvalidInput(f"checkpoint announcement path must be a non-empty string, "
                           f"got path={path!r:.200}")
    return path


@dataclass(frozen=True)
class EpisodeEvent:
    """One episode boundary, published on /rthcp/episode as JSON in a std_msgs/String.

    ``stamp_ns`` is the header.stamp of the JointState that begins ("start": the episode's first
    state) or closes ("end": its last state) the episode, so the learner cuts transitions at exact
    stamps and never stitches one across a reset. ``tick`` is the bridge's tick counter at that
    state. ``terminated`` says the end was a termination (rotor limit, failure), not a time limit,
    so the learner knows whether to bootstrap. ``truncated`` says the end came before either (the
    bridge stopped, /furuta/reset): learned from, but its return is no whole episode's.
    ``evaluation`` marks noise-free evaluation episodes.
    """

    event: str
    episode: int
    tick: int
    stamp_ns: int
    terminated: bool = False
    evaluation: bool = False
    truncated: bool = False

    def __post_init__(self):
        if self.event not in EPISODE_EVENTS:
            raise InvalidInput(f"episode event must be one of {EPISODE_EVENTS}, "
                               f"got event={self.event!r}")
        for name in ("episode", "tick", "stamp_ns"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not \
                    0 <= value <= INT64_MAX:
                # beyond int64 no bridge sent it, and as the newest record it would make
                # every real one after it read older
                raise InvalidInput(f"episode event {name} must be an integer in "
                                   f"[0, 2**63 - 1], got {name}={value!r}")
        for name in ("terminated", "evaluation", "truncated"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInput(f"episode event {name} must be a bool, "
                                   f"got {name}={getattr(self, name)!r}")
        if self.event == "start" and (self.terminated or self.truncated):
            raise InvalidInput("a 'start' episode event cannot be terminated or truncated")
        if self.terminated and self.truncated:
            raise InvalidInput("an episode ends terminated or truncated, not both")

    def to_json(self) -> str:
        return json.dumps({"event": self.event, "episode": self.episode,
                           "terminated": self.terminated, "tick": self.tick,
                           "stamp_ns": self.stamp_ns, "evaluation": self.evaluation,
                           "truncated": self.truncated},
                          separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> "EpisodeEvent":
        """Parse and validate; unknown keys are ignored so the convention can grow. Any
        failure is InvalidInput (``parse_json_object``: at most ``MAX_JSON_CHARS``)."""
        obj = parse_json_object("episode event", text)
        missing = [k for k in ("event", "episode", "tick", "stamp_ns") if k not in obj]
        if missing:
            raise InvalidInput(f"episode event lacks {missing}: {text!r:.200}")
        return cls(event=obj["event"], episode=obj["episode"], tick=obj["tick"],
                   stamp_ns=obj["stamp_ns"], terminated=obj.get("terminated", False),
                   evaluation=obj.get("evaluation", False),
                   truncated=obj.get("truncated", False))
