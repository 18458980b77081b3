"""rthcp_core.graph.planner_logic: when the planner decides, and the networks it loads."""
from __future__ import annotations

import pytest
import torch

from rthcp_core.config import ConfigError, RunConfig, from_dict
from rthcp_core.graph.planner_logic import DecisionSchedule, PlannerLogic, networks_from_payload
from rthcp_core.messages import EpisodeEvent
from rthcp_core.validation import InvalidInput

DT = 0.02
DT_NS = 20_000_000
T0 = 1_700_000_000_000_000_000


def test_decision_schedule_every_d_and_late_when_busy():
    sched = DecisionSchedule(3)
    decided = []
    for k in range(7):
        if sched.on_state():
            decided.append(k)
            sched.done()
    assert decided == [0, 3, 6] and sched.late == 0
    sched = DecisionSchedule(2)
    assert sched.on_state()                          # tick 0, inference runs long
    assert [sched.on_state() for _ in range(3)] == [False, False, False]   # ticks 1..3
    sched.done()
    assert sched.on_state() and sched.late == 1      # tick 4 (was due at 2)
    assert not sched.on_state(active=True)
    with pytest.raises(InvalidInput):
        DecisionSchedule(0)


def test_decision_schedule_does_not_call_the_first_decision_after_a_pause_late():
    # between episodes (homing on the robot) the planner is inactive: nothing is due then,
    # so the new episode's first decision is on time (it was counted late, and the planner's
    # /diagnostics said WARN "decisions late" after every homing)
    sched = DecisionSchedule(2)
    assert sched.on_state()                                      # tick 0
    sched.done()
    assert not sched.on_state()                                  # tick 1
    assert [sched.on_state(active=False) for _ in range(10)] == [False] * 10
    assert sched.on_state() and sched.late == 0                  # tick 12
    sched.done()
    assert not sched.on_state() and sched.on_state()             # ticks 13, 14: every d
    sched.done()
    assert sched.on_state(active=False) is False and sched.late == 0


def test_decision_schedule_counts_an_outage_as_no_late_decision():
    sched = DecisionSchedule(2)
    assert sched.on_state(tick=0)
    sched.done()
    assert sched.on_state(tick=30) and sched.late == 0    # ticks 1..29 never came
    sched.done()
    assert not sched.on_state(tick=31) and sched.on_state(tick=32) and sched.late == 0


def test_a_decision_from_the_previous_episode_is_not_published_or_mirrored():
    planner = PlannerLogic(2, DT)
    assert planner.on_state(T0).tick == 0
    planner.schedule.done()
    assert planner.on_state(T0 + DT_NS) is None
    job = planner.on_state(T0 + 2 * DT_NS)   # in flight while the episode changes
    assert job.tick == 2 and planner.on_state(T0 + 3 * DT_NS) is None
    planner.on_episode(EpisodeEvent("end", 0, 3, T0 + 3 * DT_NS))
    planner.on_episode(EpisodeEvent("start", 1, 4, T0 + 4 * DT_NS))
    assert planner.on_state(T0 + 4 * DT_NS) is None          # busy: due, taken once done
    assert not planner.record_plan(job, [0.5] * 5) and planner.stale_decisions == 1
    assert planner.pending(job) is None
    planner.schedule.done()
    new = planner.on_state(T0 + 5 * DT_NS)
    assert new.tick == 5 and planner.pending(new) == [0.0, 0.0]
    assert planner.schedule.late == 1        # the start's decision waited for the old one


def test_networks_from_a_learner_payload_plan_like_the_learner():
    from rthcp_core.agent.schedule import Learner
    config = from_dict(RunConfig, {"td3": {"hidden_sizes": [32, 32]}})
    learner = Learner(config, capacity=100)
    payload = learner.checkpoint_payload(step=7, episode=1)
    model, agent, meta = networks_from_payload(payload)
    assert meta["step"] == 7
    states = torch.randn(5, 4)
    torch.testing.assert_close(agent.policy(states), learner.agent.policy(states))
    actions = torch.zeros(5)
    with torch.no_grad():
        torch.testing.assert_close(model.step(states, actions), learner.model.step(states,
                                                                                  actions))
    with pytest.raises(InvalidInput, match="lacks 'agent'"):
        networks_from_payload({k: v for k, v in payload.items() if k != "agent"})


def _small_payload(**config):
    from rthcp_core.agent.schedule import Learner
    run = from_dict(RunConfig, {"td3": {"hidden_sizes": [16, 16]}, **config})
    return run, Learner(run, capacity=50).checkpoint_payload(step=7, episode=1)


@pytest.mark.parametrize("part", ["model", "actor", "optimizer"])
def test_networks_from_payload_refuses_non_finite_weights_naming_the_tensor(part):
    """A checksum-valid checkpoint of NaN weights was loaded and planned with: every score
    NaN, so every plan a random +-4 V sample. Refused; the planner keeps its weights."""
    _, payload = _small_payload()
    if part == "model":
        payload["model"]["net.0.weight"][1, 2] = float("nan")
        where = r"checkpoint model\['net.0.weight'\] has 1 non-finite"
    elif part == "actor":
        payload["agent"]["actor"]["net.2.bias"][:] = float("inf")
        where = r"checkpoint agent\['actor'\]\['net.2.bias'\] has 16 non-finite"
    else:
        payload["agent"]["critic_optimizer"]["param_groups"][0]["lr"] = 1e-3   # a float: fine
        payload["agent"]["critic1"]["net.0.weight"][0, 0] = float("nan")
        where = r"checkpoint agent\['critic1'\]\['net.0.weight'\]"
    with pytest.raises(InvalidInput, match=where):
        networks_from_payload(payload)


def test_networks_from_payload_refuses_a_checkpoint_of_another_run_configuration():
    """A TD3-baseline checkpoint (model never fitted), or one trained for 0.01 s and 8 V,
    was planned with silently: with the planner's config given, ConfigError names each
    field that differs and both values."""
    planner_run, own = _small_payload()
    networks_from_payload(own, expected=planner_run)
    _, foreign = _small_payload(algorithm="td3", delay_steps=1, model={"kind": "mlp"},
                                task={"period_s": 0.01, "max_voltage_v": 8.0})
    with pytest.raises(ConfigError, match=r"algorithm = 'td3' there, 'rthcp' here; model.kind "
                                          r"= 'mlp' there, 'hybrid' here; task.max_voltage_v = "
                                          r"8.0 there, 4.0 here; task.period_s = 0.01 there"):
        networks_from_payload(foreign, expected=planner_run)
    _, wider = _small_payload(td3={"hidden_sizes": [32, 32]})
    with pytest.raises(ConfigError, match=r"td3.hidden_sizes = \[32, 32\] there, \[16, 16\]"):
        networks_from_payload(wider, expected=planner_run)
    # networks learned on the filter's rates do not plan on the midpoint estimate's
    _, filtered = _small_payload(task={"velocity_estimate": "filter"})
    with pytest.raises(ConfigError, match=r"task.velocity_estimate = 'filter' there, 'midpoint'"):
        networks_from_payload(filtered, expected=planner_run)
    # the planner's own search settings are no property of the weights
    tuned = from_dict(RunConfig, {"td3": {"hidden_sizes": [16, 16]},
                                  "planner": {"population": 64, "elites": 8,
                                              "policy_samples": 8}})
    networks_from_payload(own, expected=tuned)


@pytest.mark.parametrize("label, mutate", [
    ("meta", lambda p: p.__setitem__("meta", 5)),
    ("config", lambda p: p.__setitem__("config", [1, 2])),
    ("model", lambda p: p.__setitem__("model", [1])),
    ("last_actor_loss", lambda p: p["agent"].__setitem__("last_actor_loss", "x")),
    ("generator", lambda p: p["agent"].__setitem__("generator", p["agent"]["generator"][:10])),
    ("optimizer", lambda p: p["agent"].__setitem__("actor_optimizer",
                                                   p["agent"]["critic_optimizer"])),
])
def test_networks_from_payload_refuses_malformed_parts_as_invalid_input(label, mutate):
    """These raised TypeError / ValueError / RuntimeError, which ended the planner's loader
    thread and so the planner node."""
    import copy
    _, payload = _small_payload()
    payload = copy.deepcopy(payload)
    mutate(payload)
    with pytest.raises((InvalidInput, ConfigError)):
        networks_from_payload(payload)


def _episode_0_with_instant_decisions(ticks: int) -> PlannerLogic:
    """d = 2, episode 0 started at T0, its first ``ticks`` states decided at once."""
    planner = PlannerLogic(2, DT)
    planner.on_episode(EpisodeEvent("start", 0, 0, T0))
    for k in range(ticks):
        if planner.on_state(T0 + k * DT_NS):
            planner.schedule.done()
    return planner


def test_no_decision_from_a_homing_state_handled_after_the_start_record():
    planner = _episode_0_with_instant_decisions(10)
    planner.on_episode(EpisodeEvent("end", 0, 9, T0 + 9 * DT_NS))
    for k in range(10, 30):
        assert planner.on_state(T0 + k * DT_NS) is None
    planner.on_episode(EpisodeEvent("start", 1, 32, T0 + 32 * DT_NS))
    assert planner.on_state(T0 + 30 * DT_NS) is None    # queued homing states: no decision
    assert planner.on_state(T0 + 31 * DT_NS) is None
    assert not planner.in_episode
    job = planner.on_state(T0 + 32 * DT_NS)              # the start state decides
    assert job is not None and job.tick == 32 and planner.pending(job) == [0.0, 0.0]
    assert planner.stale_decisions == 0 and planner.schedule.late == 0


def test_a_decision_late_at_the_end_of_an_episode_does_not_make_the_next_start_late():
    # back-to-back episodes (sim): the next start comes at the tick after the end, with no
    # inactive tick between that forgot the previous episode's due-while-busy decision
    planner = _episode_0_with_instant_decisions(8)
    assert planner.on_state(T0 + 8 * DT_NS) is not None     # runs long
    assert planner.on_state(T0 + 9 * DT_NS) is None
    assert planner.on_state(T0 + 10 * DT_NS) is None        # due while busy
    planner.on_episode(EpisodeEvent("end", 0, 10, T0 + 10 * DT_NS))
    planner.schedule.done()
    planner.on_episode(EpisodeEvent("start", 1, 11, T0 + 11 * DT_NS))
    job = planner.on_state(T0 + 11 * DT_NS)
    assert job is not None and job.tick == 11 and planner.schedule.late == 0


def test_a_start_record_after_its_state_decides_from_that_state_while_it_is_newest():
    # the state's callback ran before the record's: decide from the start state now (as
    # the runner does), not a tick later, whose plan came one tick after the executor's
    # d held ticks (a gap)
    planner = _episode_0_with_instant_decisions(10)
    planner.on_episode(EpisodeEvent("end", 0, 9, T0 + 9 * DT_NS))
    assert planner.on_state(T0 + 10 * DT_NS) is None            # not yet known as a start
    assert planner.decide_at_late_start() is None               # nothing due
    planner.on_episode(EpisodeEvent("start", 1, 10, T0 + 10 * DT_NS))
    job = planner.decide_at_late_start()
    assert job is not None and job.tick == 10 and planner.pending(job) == [0.0, 0.0]
    assert planner.decide_at_late_start() is None               # handed out once
    assert planner.record_plan(job, [0.5] * 4)
    planner.schedule.done()
    assert planner.on_state(T0 + 11 * DT_NS) is None            # next due at 12
    assert planner.on_state(T0 + 12 * DT_NS).tick == 12
    assert planner.schedule.late == 0


def test_a_start_record_later_than_a_newer_state_leaves_the_decision_to_the_next_state():
    planner = _episode_0_with_instant_decisions(10)
    planner.on_episode(EpisodeEvent("end", 0, 9, T0 + 9 * DT_NS))
    planner.on_state(T0 + 10 * DT_NS)
    planner.on_state(T0 + 11 * DT_NS)
    planner.on_episode(EpisodeEvent("start", 1, 10, T0 + 10 * DT_NS))
    assert planner.decide_at_late_start() is None               # state 10 is not the newest
    job = planner.on_state(T0 + 12 * DT_NS)
    assert job is not None and job.tick == 12 and planner.pending(job) == [0.0, 0.0]
