"""rthcp_core.messages: the joint-state and plan contents, checked."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rthcp_core.messages import (EpisodeEvent, check_plan, checkpoint_announcement_path,
                                 joint_state_fields, joint_state_sample, ns_to_stamp, plan_points,
                                 stamp_to_ns)
from rthcp_core.validation import InvalidInput

DT = 0.02
T0 = 1_700_000_000_000_000_000


def test_joint_state_round_trip_and_any_name_order():
    names, pos, vel, eff = joint_state_fields([0.1, 3.0, -1.0, 2.0], 1.5)
    assert names == ["rotor", "pendulum"] and eff == [1.5, 0.0]
    s = joint_state_sample(T0, names, pos, vel, eff)
    np.testing.assert_array_equal(s.state, [0.1, 3.0, -1.0, 2.0])
    assert s.applied_voltage_v == 1.5 and s.stamp_ns == T0
    swapped = joint_state_sample(T0, ["pendulum", "rotor"], [3.0, 0.1], [2.0, -1.0], [0.0, 1.5])
    np.testing.assert_array_equal(swapped.state, s.state)
    assert swapped.applied_voltage_v == 1.5


def test_joint_state_without_effort_has_no_voltage():
    assert joint_state_sample(T0, ["rotor", "pendulum"], [0, 0], [0, 0], []).applied_voltage_v \
        is None


@pytest.mark.parametrize("names, pos, vel, eff, field", [
    (["rotor", "arm"], [0, 0], [0, 0], [0, 0], "JointState.name"),
    (["rotor"], [0], [0], [0], "JointState.name"),
    (["rotor", "rotor"], [0, 0], [0, 0], [0, 0], "JointState.name"),
    (["rotor", "pendulum"], [0, 0, 0], [0, 0], [0, 0], "JointState.position"),
    (["rotor", "pendulum"], [0, 0], [0], [0, 0], "JointState.velocity"),
    (["rotor", "pendulum"], [0, 0], [0, 0], [0], "JointState.effort"),
    (["rotor", "pendulum"], [0, math.nan], [0, 0], [0, 0], "JointState.position[1]"),
    (["rotor", "pendulum"], [0, 0], [math.inf, 0], [0, 0], "JointState.velocity[0]"),
    (["rotor", "pendulum"], [0, 0], [0, 0], [math.nan, 0], "JointState.effort[0]"),
])
def test_bad_joint_state_is_refused_naming_the_field(names, pos, vel, eff, field):
    with pytest.raises(InvalidInput, match=field.replace("[", r"\[").replace("]", r"\]")):
        joint_state_sample(T0, names, pos, vel, eff)


def test_joint_state_without_stamp_is_refused():
    with pytest.raises(InvalidInput, match="header.stamp"):
        joint_state_sample(0, ["rotor", "pendulum"], [0, 0], [0, 0], [0, 0])


def test_stamp_conversions_invert():
    sec, nanosec = ns_to_stamp(T0 + 123)
    assert stamp_to_ns(sec, nanosec) == T0 + 123 and 0 <= nanosec < 1_000_000_000


def test_plan_points_then_check_plan_round_trip():
    actions = [0.5, -1.0, 0.25, 0.0, 1.0]
    points = plan_points(actions, delay_steps=2, period_s=DT, max_voltage_v=4.0)
    assert [round(t / DT) for t, _ in points] == [2, 3, 4, 5, 6]
    plan = check_plan([t for t, _ in points], [[v] for _, v in points], DT, 4.0)
    assert plan.offset_ticks == 2 and plan.clamped == 0
    np.testing.assert_allclose(plan.actions, actions)


@pytest.mark.parametrize("times, efforts, match", [
    ([], [], "no points"),
    ([0.04, 0.04], [[1.0], [1.0]], r"points\[1\].time_from_start .* not increasing"),
    ([0.06, 0.04], [[1.0], [1.0]], r"points\[1\].time_from_start .* not increasing"),
    ([0.04, 0.08], [[1.0], [1.0]], r"points\[1\].time_from_start .* skips ticks"),
    ([0.05], [[1.0]], "tick grid"),
    ([-0.04], [[1.0]], ">= 0"),
    ([0.04], [[1.0, 2.0]], r"points\[0\].effort has 2 values"),
    ([0.04], [[]], r"points\[0\].effort has 0 values"),
    ([0.04, 0.06], [[1.0], [math.nan]], r"points\[1\].effort\[0\]"),
    ([0.04, 0.06], [[1.0]], "2 times but 1 efforts"),
])
def test_bad_plan_is_refused_naming_the_point(times, efforts, match):
    with pytest.raises(InvalidInput, match=match):
        check_plan(times, efforts, DT, 4.0)


def test_out_of_bounds_effort_is_clamped_and_counted_or_refused():
    plan = check_plan([0.04, 0.06, 0.08], [[9.0], [-4.5], [1.0]], DT, 4.0, "clamp")
    np.testing.assert_allclose(plan.actions, [1.0, -1.0, 0.25])
    assert plan.clamped == 2
    with pytest.raises(InvalidInput, match=r"points\[0\].effort\[0\] = 9.0 V: outside"):
        check_plan([0.04, 0.06], [[9.0], [1.0]], DT, 4.0, "refuse")


@pytest.mark.parametrize("position, velocity, effort, message", [
    ([0.0, 0.0], [0.0, 1e39], [0.0, 0.0], r"velocity of 'pendulum' = 1e\+39: beyond \+-500"),
    ([0.0, 0.0], [1e20, 0.0], [0.0, 0.0], r"velocity of 'rotor' = 1e\+20: beyond \+-300"),
    ([0.0, 1e7], [0.0, 0.0], [0.0, 0.0], r"position of 'pendulum' = 10000000.0: beyond"),
    ([0.0, 0.0], [0.0, 0.0], [1e6, 0.0], r"effort of 'rotor' = 1000000.0: beyond \+-40"),
])
def test_joint_state_values_no_pendulum_can_have_are_refused_naming_them(position, velocity,
                                                                         effort, message):
    """Finite float64 values past float32 (1e39) or past what the fit survives (1e20 rad/s)
    went into D_real and broke or NaN'd every later model fit; one sample is refused now."""
    with pytest.raises(InvalidInput, match=message):
        joint_state_sample(T0, ["rotor", "pendulum"], position, velocity, effort)
    fast = joint_state_sample(T0, ["rotor", "pendulum"], [1.5, 600.0], [29.0, -49.0],
                              [4.0, 0.0])        # a wound-up pendulum at the trip limits
    assert fast.state[1] == 600.0


@pytest.mark.parametrize("text, match", [
    ('{"event":"pause","episode":0,"tick":0,"stamp_ns":0}', "event='pause'"),
    ('{"event":"end","episode":-1,"tick":0,"stamp_ns":0}', "episode=-1"),
    ('{"event":"end","episode":0,"tick":0.5,"stamp_ns":0}', "tick=0.5"),
    ('{"event":"end","episode":0,"tick":0,"stamp_ns":0,"terminated":"yes"}', "terminated='yes'"),
    ('{"event":"start","episode":0,"tick":0,"stamp_ns":0,"terminated":true}', "start"),
    ('{"event":"end","episode":0}', "lacks"),
    ('{"event":"end","episode":0,"tick":0,"stamp_ns":0,"terminated":true,"truncated":true}',
     "not both"),
    ('{"event":"end","episode":0,"tick":0,"stamp_ns":0,"truncated":1}', "truncated=1"),
    ("not json", "not JSON"),
])
def test_bad_episode_events_are_refused(text, match):
    with pytest.raises(InvalidInput, match=match):
        EpisodeEvent.from_json(text)


@pytest.mark.parametrize("text, match", [
    ("[" * 100_000 + "]" * 100_000, "too long"),          # the review's record
    ("[" * 2_000 + "]" * 2_000, "nested too deeply"),     # under the cap: RecursionError
    ('{"event":"end","episode":0,"tick":0,"stamp_ns":0,"x":"' + "a" * 70_000 + '"}',
     "too long"),
    (b"\xff\xfe{", "not JSON"),
    (None, "not JSON"),
])
def test_any_unparsable_episode_record_is_invalid_input(text, match):
    """RecursionError escaped from_json (it caught TypeError / ValueError only) and killed
    the node whose callback parsed it."""
    with pytest.raises(InvalidInput, match=match):
        EpisodeEvent.from_json(text)


@pytest.mark.parametrize("field", ["episode", "tick", "stamp_ns"])
@pytest.mark.parametrize("value", [2 ** 63, 10 ** 30])
def test_episode_record_values_beyond_int64_are_refused_naming_them(field, value):
    """A record stamped 10**30 became the newest applied; every real one was then older."""
    fields = {"event": "end", "episode": 0, "tick": 0, "stamp_ns": T0, field: value}
    with pytest.raises(InvalidInput, match=f"{field}={value}"):
        EpisodeEvent(**fields)
    with pytest.raises(InvalidInput, match=f"{field}={value}"):
        EpisodeEvent.from_json(json.dumps(fields))
    fields[field] = 2 ** 63 - 1                          # the largest int64 is a value
    assert getattr(EpisodeEvent.from_json(json.dumps(fields)), field) == 2 ** 63 - 1


@pytest.mark.parametrize("text, match", [
    ('{"path": "/ckpt/checkpoint_00000100.pt", "version": 2}', None),
    ("[" * 2_000 + "]" * 2_000, "nested too deeply"),
    ("[" * 100_000 + "]" * 100_000, "too long"),
    ('["/ckpt/a.pt"]', "JSON object"),
    ('{"version": 2}', "lacks 'path'"),
    ('{"path": 7}', "path must be a non-empty string"),
    ('{"path": ""}', "path must be a non-empty string"),
    ("{", "not JSON"),
])
def test_checkpoint_announcement_path_or_invalid_input(text, match):
    if match is None:
        assert checkpoint_announcement_path(text) == "/ckpt/checkpoint_00000100.pt"
    else:
        with pytest.raises(InvalidInput, match=match):
            checkpoint_announcement_path(text)
