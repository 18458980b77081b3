"""BridgeLogic: the bridge node's per-tick decisions (safety, homing, episodes), without ROS.

Most tests drive a scripted device whose states the test sets; the ones about the motor
use the simulated twin (SimBackend). The serial device over a pty is in test_emulator.py.
"""
import math

import numpy as np
import pytest

from rthcp_core.config import ConfigError, RunConfig, SafetyConfig, SerialConfig, TaskConfig
from rthcp_core.graph.bridge_logic import (EPISODE_ENDED, BridgeLogic, check_rotor_limits,
                                           make_backend)
from rthcp_core.graph.safety import COMMAND_TIMEOUT, OVER_VOLTAGE, ROTOR_LIMIT, VELOCITY_LIMIT
from rthcp_core.hardware.backend import Sample, SimBackend
from rthcp_core.system import task as task_fn

REST = (0.0, 0.0, 0.0, 0.0)


class Scripted:
    """A backend whose next state the test sets (``state``); records writes and resets.
    ``homes``: reset() asks for homing (a real device), else it is a twin that restarts."""

    def __init__(self, homes: bool = False):
        self.homes = homes
        self.state = np.array(REST, dtype=float)
        self.seq = -1
        self.writes: list[float] = []
        self.resets: list[int] = []
        self.applied_v = 0.0

    def open(self):
        pass

    def close(self):
        pass

    def reset(self, seed=None) -> bool:
        self.resets.append(seed)
        return not self.homes

    def read(self, timeout_s):
        self.seq += 1
        t = 0.02 * self.seq
        return Sample(self.seq, t, t, t, self.state[:2].copy(), self.state[2:].copy(),
                      self.applied_v)

    def write(self, voltage_v):
        self.writes.append(voltage_v)
        self.applied_v = voltage_v

    def diagnostics(self):
        return {}


def logic_for(backend=None, task=None, safety=None, simulated=True, **kwargs) -> BridgeLogic:
    return BridgeLogic(backend if backend is not None else Scripted(),
                       task if task is not None else TaskConfig(episode_steps=500),
                       safety if safety is not None else SafetyConfig(),
                       simulated=simulated, **kwargs)


def twin_logic(**kwargs) -> BridgeLogic:
    """BridgeLogic on an open twin, its first episode started (one tick done)."""
    sim = SimBackend(seed=0)
    sim.open()
    logic = logic_for(sim, **kwargs)
    logic.tick(0.0)
    return logic


def run(logic, n, command_v=None):
    """``n`` ticks, commanding ``command_v`` after each (as the executor would)."""
    outcomes = []
    for _ in range(n):
        outcomes.append(logic.tick(0.0))
        if command_v is not None:
            logic.command(command_v)
    return outcomes


def events(outcomes):
    found = []
    for o in outcomes:
        found += [e for e in (o.start, o.end) if e is not None]
    return [(e.event, e.episode) for e in found]


# ---------------------------------------------------------------- episodes and returns

def test_an_episode_starts_at_the_first_state_and_pays_the_voltage_held_before_each_state():
    backend = Scripted()
    logic = logic_for(backend, task=TaskConfig(episode_steps=4), run_seed=7)
    volts = [1.0, -2.0, 3.0, 0.5]
    outcomes, expected = [], 0.0
    for k in range(5):
        backend.state = np.array([0.1 * k, 0.5 * k, 0.2, -0.3])
        outcomes.append(logic.tick(0.0))
        if k >= 1:    # state k was reached under the command sent after state k - 1
            expected += float(task_fn.reward(backend.state, volts[k - 1] / 4.0))
        if k < 4:
            logic.command(volts[k])
    start, end = outcomes[0].start, outcomes[4].end
    assert [o.applied_v for o in outcomes] == [0.0] + volts
    assert (start.episode, start.tick, start.stamp_ns) == (0, 0, 0)
    assert all(o.start is None for o in outcomes[1:]) and all(o.end is None
                                                              for o in outcomes[:4])
    # the step limit: a time limit, neither terminated nor truncated
    assert (end.episode, end.tick, end.terminated, end.truncated) == (0, 4, False, False)
    assert end.stamp_ns == int(outcomes[4].sample.stamp_s * 1e9)
    assert logic.last_return == pytest.approx(expected) and logic.episodes_done == 1
    # auto_reset: the next tick resets the twin to episode 1's seed, and episode 1 starts
    nxt = logic.tick(0.0)
    assert backend.resets == [task_fn.episode_seed(7, 1)] == [7 * 100_003 + 1]
    assert nxt.start is not None and (nxt.start.episode, nxt.start.tick) == (1, 5)


def test_the_step_limit_ends_an_episode_after_episode_steps_transitions():
    logic = logic_for(task=TaskConfig(episode_steps=7))
    outcomes = run(logic, 20, command_v=0.0)
    starts = [o.start.tick for o in outcomes if o.start]
    ends = [o.end.tick for o in outcomes if o.end]
    assert ends[0] - starts[0] == 7 and starts[1] == ends[0] + 1
    assert events(outcomes)[:4] == [("start", 0), ("end", 0), ("start", 1), ("end", 1)]


def test_the_tasks_termination_ends_the_episode_below_the_safety_limit_with_0_v():
    backend = Scripted()
    logic = logic_for(backend)
    run(logic, 3, command_v=-2.0)
    theta = 1.99                      # past arccos(-0.4) = 1.982, inside the 2.0 rad limit
    assert math.cos(theta) < TaskConfig().rotor_limit_cos and theta < SafetyConfig().rotor_limit_rad
    backend.state = np.array([theta, 0.0, 1.0, 0.0])
    outcome = logic.tick(0.0)
    assert outcome.trip is None and logic.safety.trips[ROTOR_LIMIT] == 0
    assert outcome.end.terminated and not outcome.end.truncated
    # the policy's last command does not keep pushing the rotor out (it would, for up to
    # command_timeout_ticks, without the end dropping it)
    assert outcome.voltage_v == 0.0 and backend.writes[-1] == 0.0
    assert outcome.reason == EPISODE_ENDED


def test_a_safety_trip_writes_0_v_at_once_and_ends_the_episode_terminated():
    backend = Scripted()
    logic = logic_for(backend, auto_reset=False)
    run(logic, 3, command_v=3.0)
    assert backend.writes[-1] == 3.0
    backend.state = np.array([0.2, 0.0, 31.0, 0.0])     # rotor faster than 30 rad/s
    outcome = logic.tick(0.0)
    assert outcome.trip == VELOCITY_LIMIT and outcome.reason == VELOCITY_LIMIT
    assert outcome.voltage_v == 0.0 and backend.writes[-1] == 0.0
    assert outcome.end.terminated and logic.phase == "idle"
    assert logic.command(3.0) is None and backend.writes[-1] == 0.0   # no episode: ignored


def test_the_rotor_limit_trips_with_the_task_termination():
    backend = Scripted()
    logic = logic_for(backend, auto_reset=False)
    run(logic, 2, command_v=-3.0)
    backend.state = np.array([2.05, 0.0, 2.0, 0.0])
    outcome = logic.tick(0.0)
    assert outcome.trip == ROTOR_LIMIT and outcome.reason == ROTOR_LIMIT
    assert outcome.voltage_v == 0.0 and outcome.end.terminated


def test_every_nth_episode_is_an_evaluation():
    logic = logic_for(task=TaskConfig(episode_steps=1), eval_every=3)
    outcomes = run(logic, 12)          # 2 ticks an episode: start; end (the next resets)
    starts = [o.start for o in outcomes if o.start]
    ends = [o.end for o in outcomes if o.end]
    assert [e.episode for e in starts] == list(range(6)) == [e.episode for e in ends]
    assert [e.evaluation for e in starts] == [False, False, True] * 2
    assert [e.evaluation for e in ends] == [False, False, True] * 2
    never = logic_for(task=TaskConfig(episode_steps=1), eval_every=0)
    assert not any(o.start.evaluation for o in run(never, 9) if o.start)


def test_max_episodes_then_idle_until_a_reset_request():
    backend = Scripted()
    logic = logic_for(backend, task=TaskConfig(episode_steps=2), max_episodes=2)
    outcomes = run(logic, 20, command_v=1.0)
    assert events(outcomes) == [("start", 0), ("end", 0), ("start", 1), ("end", 1)]
    assert logic.phase == "idle" and logic.episodes_done == 2 and len(backend.resets) == 1
    # idle: states go on, at 0 V, and commands are ignored
    assert outcomes[-1].voltage_v == 0.0 and logic.commands_ignored >= 10
    reply = logic.request_reset()
    assert reply.accepted and reply.message == "reset now, then episode 2 starts"
    more = run(logic, 10, command_v=1.0)
    assert events(more) == [("start", 2), ("end", 2)] and logic.phase == "idle"
    assert len(backend.resets) == 2


def test_without_auto_reset_each_episode_waits_for_a_reset_request():
    backend = Scripted()
    logic = logic_for(backend, task=TaskConfig(episode_steps=2), auto_reset=False)
    assert events(run(logic, 8)) == [("start", 0), ("end", 0)]
    assert logic.phase == "idle" and backend.resets == []
    logic.request_reset()
    assert events(run(logic, 8)) == [("start", 1), ("end", 1)]
    assert backend.resets == [task_fn.episode_seed(0, 1)]


# ---------------------------------------------------------------- reset requests

def test_a_reset_request_during_an_episode_ends_it_truncated_at_the_next_tick():
    backend = Scripted()
    logic = logic_for(backend)
    run(logic, 5, command_v=0.5)
    reply = logic.request_reset()
    assert reply.accepted and reply.message == "episode 0 ends at the next tick, then reset"
    end = logic.tick(0.0).end
    assert (end.episode, end.terminated, end.truncated) == (0, False, True)
    assert logic.phase == "reset"
    nxt = run(logic, 5)
    assert events(nxt) == [("start", 1)] and len(backend.resets) == 1


def test_a_reset_request_while_a_reset_is_under_way_is_ignored():
    # kept, it would end the next episode at its first tick
    backend = Scripted()
    logic = logic_for(backend)
    run(logic, 3)
    logic.request_reset()
    logic.tick(0.0)                                 # the episode ended: phase reset
    for phase in ("reset", "start"):
        assert logic.phase == phase
        reply = logic.request_reset()
        assert not reply.accepted and reply.message.startswith(f"ignored: a reset is "
                                                               f"already under way (phase {phase})")
        logic.begin_tick()                          # reset -> start (the twin restarted)
    assert events(run(logic, 10)) == [("start", 1)]


def test_a_reset_request_while_homing_is_ignored():
    backend = Scripted(homes=True)
    logic = logic_for(backend, simulated=False, safety=SafetyConfig(settle_ticks=3))
    backend.state = np.array([0.3, 0.0, 0.0, 0.0])
    run(logic, 2)
    assert logic.phase == "homing"
    assert not logic.request_reset().accepted
    backend.state = np.array(REST)
    outcomes = run(logic, 30)
    assert events(outcomes) == [("start", 0)] and logic.phase == "episode"


# ---------------------------------------------------------------- homing and voltages

def test_a_device_homes_first_then_the_episode_starts_at_the_next_state():
    config = SafetyConfig(settle_ticks=3)
    backend = Scripted(homes=True)
    logic = logic_for(backend, simulated=False, safety=config)
    assert logic.phase == "reset"
    backend.state = np.array([0.4, 0.0, -0.5, 0.0])
    first = logic.tick(0.0)
    assert backend.resets == [0] and logic.phase == "homing" and first.start is None
    expected = config.homing_kp_v_per_rad * 0.4 + config.homing_kd_v_s_per_rad * -0.5
    assert first.voltage_v == pytest.approx(min(expected, config.homing_max_voltage_v))
    assert backend.writes == [0.0, first.voltage_v]  # 0 V at the reset, then the PD
    assert logic.command(2.0) is None                # no policy command while homing
    second = logic.tick(0.0)                         # the same voltage: kept alive
    assert second.keep_alive and backend.writes[-1] == first.voltage_v
    backend.state = np.array(REST)                   # centred, hanging still
    outcomes = run(logic, 10)
    started = [i for i, o in enumerate(outcomes) if o.start is not None]
    assert logic.homing.succeeded and len(started) == 1
    # centre, then 3 settled ticks (done: 0 V), then the first state of the episode
    assert started[0] == 4 and outcomes[started[0] - 1].voltage_v == 0.0
    assert logic.command(1.0) == (1.0, None) and backend.writes[-1] == 1.0


def test_a_device_keeps_an_unchanged_voltage_alive_after_the_publish_and_a_command_wins():
    backend = Scripted(homes=True)
    logic = logic_for(backend, simulated=False, safety=SafetyConfig(settle_ticks=1,
                                                                      command_timeout_ticks=5))
    run(logic, 4)
    assert logic.phase == "episode"
    logic.command(1.5)
    before = len(backend.writes)
    outcome = logic.on_sample(logic.read(0.0), 0)
    assert outcome.keep_alive and len(backend.writes) == before   # not yet written again
    assert logic.keep_alive(outcome.voltage_v) and backend.writes[before:] == [1.5]
    outcome = logic.on_sample(logic.read(0.0), 0)
    logic.command(-1.0)                                 # arrived while publishing
    assert not logic.keep_alive(outcome.voltage_v) and backend.writes[-1] == -1.0
    # a device's effort is its own report of the previous tick
    assert logic.on_sample(logic.read(0.0), 0).applied_v == 1.5


def test_a_twin_state_carries_the_voltage_it_was_stepped_with_not_a_later_command():
    logic = twin_logic()
    logic.command(1.0)
    sample = logic.read(0.0)                  # stepped with 1.0 V
    logic.command(2.0)                        # the next command, landing before on_sample
    assert logic.on_sample(sample, 0).applied_v == 1.0
    assert logic.tick(0.0).applied_v == 2.0


def test_a_command_older_than_the_timeout_is_replaced_by_0_v():
    logic = twin_logic()
    logic.command(1.0)
    written = [logic.tick(0.0) for _ in range(4)]
    assert [t.voltage_v for t in written] == [1.0, 1.0, 0.0, 0.0]
    assert written[2].reason == COMMAND_TIMEOUT and logic.safety.trips[COMMAND_TIMEOUT] == 1
    assert logic.backend._voltage_v == 0.0
    assert logic.stale_ticks == 3          # episode ticks stepped without a new command


def test_an_over_voltage_command_is_refused_to_0_v_or_clamped():
    logic = twin_logic()
    logic.command(2.0)
    assert logic.command(9.0) == (0.0, OVER_VOLTAGE) and logic.backend._voltage_v == 0.0
    assert logic.tick(0.0).voltage_v == 0.0
    clamp = logic_for(Scripted(), safety=SafetyConfig(over_voltage="clamp"))
    clamp.tick(0.0)
    assert clamp.command(-9.0) == (-4.0, OVER_VOLTAGE)


def test_the_twin_pushed_out_trips_to_0_v_and_the_episode_ends():
    sim = SimBackend(seed=0)
    sim.open()
    logic = logic_for(sim, safety=SafetyConfig(rotor_velocity_limit_rad_s=4.0),
                      auto_reset=False)
    outcomes = []
    for _ in range(200):
        logic.command(-3.0)                           # push the rotor outwards
        outcomes.append(logic.tick(0.0))
        if outcomes[-1].trip:
            break
    assert outcomes[-1].trip == VELOCITY_LIMIT and outcomes[-1].voltage_v == 0.0
    assert outcomes[-1].end.terminated and outcomes[-2].voltage_v == -3.0
    after = [logic.tick(0.0) for _ in range(3)]
    assert all(t.voltage_v == 0.0 for t in after)
    assert after[-1].sample.applied_voltage_v == pytest.approx(0.0, abs=1e-3)


# ---------------------------------------------------------------- shutdown, limits, seeds

def test_stopping_mid_episode_gives_a_truncated_end_record_at_the_newest_state():
    logic = logic_for(eval_every=1)
    outcomes = run(logic, 5)
    end = logic.end_running_episode("bridge stopped")
    assert (end.event, end.episode, end.terminated, end.truncated) == ("end", 0, False, True)
    assert end.tick == outcomes[0].start.tick + 4
    assert end.stamp_ns == int(outcomes[-1].sample.stamp_s * 1e9) and end.evaluation
    assert logic.phase == "idle" and logic.end_running_episode("again") is None
    resetting = logic_for(task=TaskConfig(episode_steps=2))
    run(resetting, 3)                                  # ended by its limit: phase reset
    assert resetting.end_running_episode("bridge stopped") is None


def test_a_safety_rotor_limit_below_the_tasks_is_refused_naming_both():
    with pytest.raises(ConfigError, match=r"safety.rotor_limit_rad = 1.9: must be >= .*"
                                          r"task.rotor_limit_cos = -0.4\) = 1.9823 rad"):
        logic_for(safety=SafetyConfig(rotor_limit_rad=1.9))
    check_rotor_limits(TaskConfig(), SafetyConfig())              # the shipped defaults
    check_rotor_limits(TaskConfig(rotor_limit_cos=0.5), SafetyConfig(rotor_limit_rad=1.1,
                                                                    rotor_rearm_rad=0.9))
    with pytest.raises(ConfigError):
        check_rotor_limits(TaskConfig(rotor_limit_cos=0.0), SafetyConfig(rotor_limit_rad=1.5,
                                                                        rotor_rearm_rad=1.0))


def test_the_shipped_bridge_config_is_consistent():
    import pathlib

    import yaml
    params = yaml.safe_load((pathlib.Path(__file__).parents[2] / "config" / "bridge.yaml")
                            .read_text())["bridge"]["ros__parameters"]
    safety = SafetyConfig(**params["safety"])
    check_rotor_limits(TaskConfig(**params["task"]), safety)
    assert safety.rotor_limit_rad == SafetyConfig().rotor_limit_rad


def test_episode_seed_is_one_rule():
    assert task_fn.episode_seed(3, 5) == 3 * 100_003 + 5
    assert len({task_fn.episode_seed(s, e) for s in range(4) for e in range(1000)}) == 4000


# --------------------------------------------------------------------------- make_backend

def test_make_backend_sim_is_the_runs_twin_seeded_as_episode_0():
    run = RunConfig(seed=3)
    sim = make_backend("sim", run, SafetyConfig(), SerialConfig())
    assert isinstance(sim, SimBackend) and sim.period_s == run.task.period_s
    twin = SimBackend(seed=task_fn.episode_seed(3, 0))
    sim.open()
    twin.open()
    assert np.array_equal(sim.read(0.0).state, twin.read(0.0).state)


def test_make_backend_serial_is_the_robot_unopened_with_the_safety_limit():
    from rthcp_core.hardware import protocol as proto
    from rthcp_core.hardware.serial_backend import SerialBackend
    backend = make_backend("serial", RunConfig(), SafetyConfig(max_voltage_v=3.0),
                           SerialConfig(port="/nonexistent/ttyACM9"))
    assert isinstance(backend, SerialBackend) and backend.phase == "closed"
    assert backend.requested_config.max_voltage_mv == proto.volts_to_mv(3.0)


def test_make_backend_refuses_a_device_period_other_than_the_tasks():
    with pytest.raises(ConfigError, match=r"serial.period_s = 0.01: must equal task.period_s "
                                          r"\(0.02\)"):
        make_backend("serial", RunConfig(), SafetyConfig(), SerialConfig(period_s=0.01))
    with pytest.raises(ConfigError, match="backend = 'usb'"):
        make_backend("usb", RunConfig(), SafetyConfig(), SerialConfig())
