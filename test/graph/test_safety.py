"""Safety: every trip leaves 0 V; limits have hysteresis; homing centres the twin gently."""
import math

import numpy as np
import pytest

from rthcp_core.config import ConfigError, SafetyConfig
from rthcp_core.graph.safety import (COMMAND_TIMEOUT, NON_FINITE, OVER_VOLTAGE, ROTOR_LIMIT,
                                     VELOCITY_LIMIT, HomingRoutine, SafetyLayer)
from rthcp_core.system.twin import FurutaTwinEnv
from rthcp_core.validation import InvalidInput

STILL = (0.0, 0.0)


def layer(**overrides) -> SafetyLayer:
    return SafetyLayer(SafetyConfig(**overrides))


def test_commands_within_limits_pass_unchanged_and_are_held():
    safety = layer()
    assert safety.check_state((0.3, 1.0), (2.0, -3.0)) is None
    assert safety.filter_command(-3.5, now_tick=10) == (-3.5, None)
    assert safety.output(11) == (-3.5, None)
    assert not safety.trips


@pytest.mark.parametrize("voltage", [4.5, -12.0, 1e9])
def test_over_voltage_is_refused_to_zero_by_default(voltage):
    safety = layer()
    safety.filter_command(2.0, 0)
    assert safety.filter_command(voltage, 1) == (0.0, OVER_VOLTAGE)
    assert safety.output(2) == (0.0, None)
    assert safety.trips[OVER_VOLTAGE] == 1


def test_over_voltage_can_clamp_instead():
    safety = layer(over_voltage="clamp")
    assert safety.filter_command(-7.0, 0) == (-4.0, OVER_VOLTAGE)
    assert safety.filter_command(4.0, 1) == (4.0, None)


@pytest.mark.parametrize("voltage", [math.nan, math.inf, None, "3"])
def test_non_finite_or_non_numeric_commands_give_zero(voltage):
    safety = layer()
    assert safety.filter_command(voltage, 0) == (0.0, NON_FINITE)


def test_rotor_limit_trips_to_zero_and_rearms_only_below_the_hysteresis_band():
    safety = layer(rotor_limit_rad=1.9, rotor_rearm_rad=1.5)
    safety.filter_command(-3.0, 0)
    assert safety.check_state((1.95, 0.0), STILL) == ROTOR_LIMIT
    assert safety.check_state((2.05, 0.0), STILL) == ROTOR_LIMIT   # still beyond: same trip
    assert safety.output(1) == (0.0, ROTOR_LIMIT)           # the held command is dropped
    assert safety.filter_command(-3.0, 1) == (0.0, ROTOR_LIMIT)
    for theta in (1.8, 1.6, -1.7):                          # inside the band: still tripped
        assert safety.check_state((theta, 0.0), STILL) == ROTOR_LIMIT
        assert safety.filter_command(2.0, 2)[0] == 0.0
    assert safety.check_state((1.4, 0.0), STILL) is None     # re-armed
    assert safety.output(2) == (0.0, None)                   # ... but no stale command
    assert safety.filter_command(2.0, 3) == (2.0, None)
    assert safety.trips[ROTOR_LIMIT] == 1                    # one trip, not one per tick
    assert safety.check_state((-1.91, 0.0), STILL) == ROTOR_LIMIT
    assert safety.trips[ROTOR_LIMIT] == 2


def test_velocity_limit_trips_and_rearms_below_its_fraction():
    safety = layer(rotor_velocity_limit_rad_s=30.0, pendulum_velocity_limit_rad_s=50.0,
                   velocity_rearm_fraction=0.5)
    safety.filter_command(1.0, 0)
    assert safety.check_state(STILL, (0.0, 51.0)) == VELOCITY_LIMIT
    assert safety.output(0) == (0.0, VELOCITY_LIMIT)
    assert safety.check_state(STILL, (0.0, 30.0)) == VELOCITY_LIMIT   # above 25: latched
    assert safety.check_state(STILL, (-14.0, 24.0)) is None
    assert safety.check_state(STILL, (-31.0, 0.0)) == VELOCITY_LIMIT
    assert safety.trips[VELOCITY_LIMIT] == 2


def test_non_finite_state_trips():
    safety = layer()
    safety.filter_command(1.0, 0)
    assert safety.check_state((math.nan, 0.0), STILL) == NON_FINITE
    assert safety.check_state(STILL, (math.inf, 0.0)) == NON_FINITE
    assert safety.trips[NON_FINITE] == 1                     # one trip, not one per tick
    assert safety.output(0) == (0.0, NON_FINITE)
    assert safety.filter_command(1.0, 1, homing=True) == (0.0, NON_FINITE)  # homing too
    assert safety.check_state(STILL, STILL) is None


def test_command_timeout_after_more_than_two_ticks():
    safety = layer(command_timeout_ticks=2)
    assert safety.output(0) == (0.0, COMMAND_TIMEOUT)        # nothing commanded yet
    safety.filter_command(1.5, 10)
    assert safety.output(11) == (1.5, None)
    assert safety.output(12) == (1.5, None)
    assert safety.output(13) == (0.0, COMMAND_TIMEOUT)
    assert safety.output(14) == (0.0, COMMAND_TIMEOUT)
    assert safety.trips[COMMAND_TIMEOUT] == 1
    safety.filter_command(1.0, 14)
    assert safety.output(15) == (1.0, None)
    assert safety.output(3) == (0.0, COMMAND_TIMEOUT)        # ticks went backwards


def test_a_timed_out_command_stays_dead_if_the_ticks_then_go_back_within_its_window():
    safety = layer(command_timeout_ticks=2)
    safety.filter_command(1.5, 10)
    assert safety.output(20) == (0.0, COMMAND_TIMEOUT)
    # a device restart numbers its ticks from before the timeout: the old command must not
    # come back to life, only a new one may
    assert safety.output(11)[0] == 0.0
    safety.filter_command(-0.5, 11)
    assert safety.output(11) == (-0.5, None)


def test_homing_commands_may_only_push_inwards_while_the_rotor_is_tripped():
    safety = layer(homing_max_voltage_v=1.5)
    safety.check_state((2.1, 0.0), STILL)              # past the 2.0 rad default limit
    # theta > 0: a positive voltage drives theta negative, i.e. back towards the centre
    assert safety.filter_command(3.0, 0, homing=True) == (1.5, None)
    assert safety.output(1) == (1.5, None)
    assert safety.filter_command(-1.0, 1, homing=True) == (0.0, ROTOR_LIMIT)
    assert safety.filter_command(1.0, 2) == (0.0, ROTOR_LIMIT)   # policy: still 0 V


def test_clear_command_forgets_the_held_voltage():
    safety = layer()
    safety.filter_command(2.0, 5)
    safety.clear_command()
    assert safety.output(5) == (0.0, COMMAND_TIMEOUT)


def test_check_state_names_bad_shapes():
    with pytest.raises(InvalidInput, match="angles"):
        layer().check_state((0.0, 0.0, 0.0), STILL)


@pytest.mark.parametrize("overrides, name", [
    ({"rotor_rearm_rad": 2.0}, "rotor_rearm_rad"),
    ({"over_voltage": "ignore"}, "over_voltage"),
    ({"homing_max_voltage_v": 5.0}, "homing_max_voltage_v"),
    ({"command_timeout_ticks": 0}, "command_timeout_ticks"),
    ({"velocity_rearm_fraction": 1.0}, "velocity_rearm_fraction"),
])
def test_safety_config_refuses_inconsistent_values(overrides, name):
    with pytest.raises(ConfigError, match=name):
        SafetyConfig(**overrides)


# ------------------------------------------------------------------ homing

def _home(start, config=None, max_ticks=3000):
    env = FurutaTwinEnv()
    obs, _ = env.reset(seed=0, options={"state": start})
    routine = HomingRoutine(config, period_s=env.task.period_s)
    voltages = []
    for _ in range(max_ticks):
        step = routine.step(obs[:2], obs[2:])
        voltages.append(step.voltage_v)
        if step.done:
            return routine, step, obs, voltages
        obs, *_ = env.step(np.array([step.voltage_v / env.task.max_voltage_v]))
    raise AssertionError("homing never finished")


@pytest.mark.parametrize("start", [(1.8, 0.0, 0.0, 0.0), (-1.7, 0.4, 1.0, -2.0),
                                   (0.3, math.pi - 0.2, 0.0, 0.0)])
def test_homing_centres_the_rotor_and_waits_for_the_pendulum(start):
    config = SafetyConfig()
    routine, step, obs, voltages = _home(start, config)
    assert step == (0.0, True, "done") and routine.succeeded
    assert abs(obs[0]) < config.homing_tolerance_rad
    assert abs(math.remainder(obs[1], 2 * math.pi)) < config.settle_angle_rad
    assert abs(obs[3]) < config.settle_rate_rad_s
    assert max(map(abs, voltages)) <= config.homing_max_voltage_v
    assert routine.ticks >= config.settle_ticks


def test_homing_pushes_towards_the_centre():
    routine = HomingRoutine()
    assert routine.step((1.0, 0.0), STILL).voltage_v > 0
    routine.reset()
    assert routine.step((-1.0, 0.0), STILL).voltage_v < 0


def test_homing_gives_up_with_zero_volts_after_its_timeout():
    routine = HomingRoutine(SafetyConfig(homing_timeout_s=0.1), period_s=0.02)
    steps = [routine.step((1.0, 0.5), (0.0, 3.0)) for _ in range(10)]
    assert steps[-1] == (0.0, True, "timeout") and not routine.succeeded
    assert sum(not s.done for s in steps) == 5


def test_homing_settles_only_after_settle_ticks_consecutive_still_centred_ticks():
    config = SafetyConfig(settle_ticks=3)
    routine = HomingRoutine(config)
    # centring needs the rotor slow as well as near 0
    assert routine.step((0.0, 0.0), (0.5, 0.0)).phase == "centre"
    assert routine.step((0.0, 0.0), STILL).phase == "settle"
    hanging = (0.0, 2 * math.pi + 0.01)                     # a full turn away: hanging
    assert not routine.step(hanging, STILL).done
    assert not routine.step(hanging, STILL).done
    assert not routine.step((0.0, 0.5), STILL).done         # swinging: the count restarts
    assert not routine.step(hanging, STILL).done
    assert not routine.step(hanging, STILL).done
    assert not routine.step((0.1, 2 * math.pi), STILL).done  # rotor off centre: restarts
    assert not routine.step(hanging, STILL).done
    assert not routine.step(hanging, STILL).done
    assert routine.step(hanging, STILL) == (0.0, True, "done")   # the 3rd in a row
    assert routine.succeeded and routine.step(hanging, STILL) == (0.0, True, "done")


def test_homing_refuses_a_non_finite_state():
    with pytest.raises(InvalidInput, match="non-finite"):
        HomingRoutine().step((math.nan, 0.0), STILL)


@pytest.mark.parametrize("trip, one_condition", [
    ((2.1, 0.0, 0.0, 0.0), (1.4, 0.0, 25.0, 0.0)),   # rotor limit; back inside, but 25 > 15
    ((0.0, 0.0, 31.0, 0.0), (1.9, 0.0, 1.0, 0.0)),   # velocity limit; slow, but 1.9 > 1.5
])
def test_a_trip_rearms_only_with_the_rotor_back_inside_and_the_speeds_low(trip, one_condition):
    """docs/design.md (Safety): a trip stays until the rotor is within rotor_rearm_rad AND the speeds are
    below half their limits, whichever limit tripped."""
    safety = layer()
    reason = safety.check_state(trip[:2], trip[2:])
    assert reason in (ROTOR_LIMIT, VELOCITY_LIMIT)
    # only one of the two conditions holds: still tripped (as the same trip)
    assert safety.check_state(one_condition[:2], one_condition[2:]) == reason
    assert safety.filter_command(1.0, 0) == (0.0, reason)
    assert safety.check_state((1.4, 0.0), (1.0, 0.0)) is None        # both: re-armed
    assert safety.filter_command(1.0, 1) == (1.0, None)
    assert sum(safety.trips.values()) == 1
