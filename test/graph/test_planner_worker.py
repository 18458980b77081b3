"""rthcp_core.graph.planner_worker: the planner node's decisions, weight swaps, loader and
choice of d, driven with a fake controller and plain callables instead of ROS."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rthcp_core.agent.schedule import Learner
from rthcp_core.config import ConfigError, RunConfig, from_dict
from rthcp_core.graph import planner_worker
from rthcp_core.graph.node_params import PlannerParams
from rthcp_core.graph.planner_worker import PlannerWorker, choose_delay, start_networks
from rthcp_core.messages import EpisodeEvent
from rthcp_core.storage.checkpoint import checkpoint_path, save_checkpoint

from recording_logger import RecordingLogger

DT = 0.02
DT_NS = 20_000_000
T0 = 1_700_000_000_000_000_000
WAIT_S = 10.0
SMALL = {"td3": {"hidden_sizes": [16, 16]}}


def _run(**config) -> RunConfig:
    return from_dict(RunConfig, {**SMALL, **config})


class FakeController:
    """Plans ``actions`` (normalised) for every decision and records what it was given;
    ``hold`` makes a decision wait until it is set (a long inference)."""

    planner = None

    def __init__(self, model=None, agent=None, training_step=None, actions=(0.5, -0.25, 1.0)):
        self.networks = (model, agent)
        self.training_step = training_step
        self.actions = list(actions)
        self.events: list = []
        self.decisions: list[dict] = []
        self.warmups: list[int] = []
        self.entered = threading.Event()
        self.hold = threading.Event()
        self.hold.set()
        self.fail = False

    def reset(self) -> None:
        self.events.append("reset")

    def set_networks(self, model, agent) -> None:
        self.events.append("set_networks")
        self.networks = (model, agent)

    def warmup(self, pending_steps: int) -> None:
        self.warmups.append(pending_steps)

    def decide(self, state, pending, explore, start_tick=None):
        self.events.append("decide")
        self.decisions.append({"state": np.asarray(state).tolist(), "pending": list(pending),
                               "explore": explore, "start_tick": start_tick,
                               "networks": self.networks})
        self.entered.set()
        assert self.hold.wait(WAIT_S)
        self.events.append("decided")
        if self.fail:
            raise RuntimeError("boom")
        return np.array(self.actions)

    def noise_std(self) -> float:
        return 0.3


class Harness:
    """A PlannerWorker with its callables recorded."""

    def __init__(self, run: RunConfig | None = None, params: PlannerParams | None = None,
                 times=None, **controller) -> None:
        self.plans: list[tuple[int, list[tuple[float, float]]]] = []
        self.logs: list[tuple[str, str]] = []
        self.exits: list[str] = []
        self.published = threading.Semaphore(0)
        self.logged = threading.Semaphore(0)

        def make(model, agent, training_step):
            self.controller = FakeController(model, agent, training_step, **controller)
            return self.controller

        self.worker = PlannerWorker(run or _run(delay_steps=2), params or PlannerParams(),
                                    self.publish, RecordingLogger(self.logs, self.logged.release),
                                    self.exits.append,
                                    controller_for=make, times=times)

    def publish(self, stamp_ns, points) -> None:
        self.plans.append((stamp_ns, list(points)))
        self.published.release()

    def wait_plans(self, n: int) -> None:
        for _ in range(n):
            assert self.published.acquire(timeout=WAIT_S), (self.plans, self.logs)

    def wait_log(self, level: str, start: str) -> str:
        while True:
            for lvl, text in self.logs:
                if lvl == level and text.startswith(start):
                    return text
            assert self.logged.acquire(timeout=WAIT_S), self.logs

    def wait_idle(self) -> None:
        """Until the worker finished its decision (the schedule takes the next one)."""
        for _ in range(int(WAIT_S / 0.01)):
            if not self.worker.schedule.busy:
                return
            time.sleep(0.01)
        raise AssertionError("the decision did not finish")


@pytest.fixture
def harness():
    made: list[Harness] = []

    def build(*args, **kwargs) -> Harness:
        made.append(Harness(*args, **kwargs))
        return made[-1]

    yield build
    for h in made:
        h.controller.hold.set()
        h.worker.stop()


def _checkpoint(tmp_path, run: RunConfig, version: int, step: int):
    payload = Learner(run, capacity=20).checkpoint_payload(step, 1)
    payload["meta"]["version"] = version
    return save_checkpoint(checkpoint_path(tmp_path, step), payload)


# ---------------------------------------------------------------- decisions


def test_a_decision_is_planned_from_the_mirror_and_published_with_its_stamp(harness):
    h = harness()
    h.worker.start()
    assert h.controller.warmups == [2] * 10 and h.worker.delay_steps == 2
    h.worker.on_state(T0, np.array([0.1, 0.2, 0.3, 0.4]))
    h.wait_plans(1)
    h.wait_idle()
    # actions[j] is for tick 0 + d + j, due (d + j) dt after the state's stamp, in volts
    assert h.plans == [(T0, [(0.04, 2.0), (0.06, -1.0), (0.08, 4.0)])]
    assert h.controller.decisions[0] == {"state": [0.1, 0.2, 0.3, 0.4], "pending": [0.0, 0.0],
                                         "explore": True, "start_tick": 2,
                                         "networks": h.controller.networks}
    h.worker.on_state(T0 + DT_NS, np.zeros(4))                  # tick 1: not due
    h.worker.on_state(T0 + 2 * DT_NS, np.ones(4))               # tick 2: d later
    h.wait_plans(1)
    assert h.plans[1][0] == T0 + 2 * DT_NS and len(h.plans) == 2
    # the executor plays the first plan's actions at ticks 2, 3: pending for this decision
    assert h.controller.decisions[1]["pending"] == [0.5, -0.25]
    assert h.controller.decisions[1]["start_tick"] == 4
    h.wait_idle()
    values = h.worker.values(realtime=False, plan_subscribers=2, states_refused=1)
    assert values["decisions"] == 2 and values["ticks"] == 3 and values["late_decisions"] == 0
    assert values["plan_subscribers"] == 2 and values["states_refused"] == 1
    assert values["noise_std"] == 0.3 and values["t_i_ms_max"] >= values["t_i_ms_p50"] >= 0


def test_a_decision_due_while_one_runs_is_taken_late_and_a_failure_sends_no_plan(harness):
    h = harness()
    h.worker.start()
    h.controller.hold.clear()
    h.controller.fail = True
    h.worker.on_state(T0, np.zeros(4))
    assert h.controller.entered.wait(WAIT_S)
    for k in (1, 2, 3):                                          # tick 2 due while busy
        h.worker.on_state(T0 + k * DT_NS, np.zeros(4))
    h.controller.hold.set()
    text = h.wait_log("error", "decision at tick 0")
    assert text == "decision at tick 0 failed: RuntimeError: boom"
    h.wait_idle()
    h.controller.fail = False
    h.worker.on_state(T0 + 4 * DT_NS, np.zeros(4))              # the late decision
    h.wait_plans(1)
    h.wait_idle()
    assert [stamp for stamp, _ in h.plans] == [T0 + 4 * DT_NS]
    assert h.worker.decision_failures == 1 and h.worker.schedule.late == 1
    assert h.exits == []                                          # the worker lives on


def test_an_evaluation_episode_plans_without_noise_and_a_late_start_record_decides(harness):
    h = harness()
    h.worker.start()
    h.worker.on_episode(EpisodeEvent("start", 0, 0, T0, evaluation=True))
    h.worker.on_state(T0, np.zeros(4))
    h.wait_plans(1)
    h.wait_idle()
    assert h.controller.decisions[0]["explore"] is False and h.worker.train_ticks == 0
    assert h.worker.values(False, 0, 0)["noise_std"] == 0.0
    h.worker.on_episode(EpisodeEvent("end", 0, 0, T0))
    # the start state's callback runs before its record: the record decides from it
    h.worker.on_state(T0 + DT_NS, np.full(4, 0.5))
    assert len(h.plans) == 1
    h.worker.on_episode(EpisodeEvent("start", 1, 1, T0 + DT_NS))
    h.wait_plans(1)
    h.wait_idle()
    assert h.plans[1][0] == T0 + DT_NS
    late = h.controller.decisions[1]
    assert (late["state"], late["pending"], late["explore"], late["start_tick"]) == (
        [0.5] * 4, [0.0, 0.0], True, 3)
    assert h.controller.events.count("reset") == 2               # each episode: no warm start
    h.worker.on_state(T0 + 2 * DT_NS, np.zeros(4))
    assert h.worker.train_ticks == 1 and h.worker.training_step() == 1


# ---------------------------------------------------------------- weights


def test_new_weights_go_in_between_two_decisions_never_during_one(harness, tmp_path):
    run = _run(delay_steps=2)
    h = harness(run)
    old = h.controller.networks
    path = _checkpoint(tmp_path, run, version=5, step=300)
    h.worker.start()
    h.controller.hold.clear()
    h.worker.on_state(T0, np.zeros(4))
    assert h.controller.entered.wait(WAIT_S)
    assert h.worker.load(str(path))                              # staged mid-decision
    time.sleep(0.2)                                              # a swap now would show
    assert h.controller.events == ["decide"] and h.worker.version == -1
    h.controller.hold.set()
    text = h.wait_log("info", "planning with checkpoint version")
    assert text == f"planning with checkpoint version 5 ({path})"
    assert h.controller.events == ["decide", "decided", "set_networks"]
    assert h.controller.decisions[0]["networks"] == old          # the decision kept its own
    h.wait_idle()
    assert h.worker.swaps == 1 and h.worker.version == 5 and h.worker.learner_step == 300
    assert h.worker.training_step() == 300                       # the learner's noise step
    h.worker.on_state(T0 + DT_NS, np.zeros(4))
    h.worker.on_state(T0 + 2 * DT_NS, np.zeros(4))
    h.wait_plans(2)
    assert h.controller.decisions[1]["networks"] != old
    assert not np.isnan(h.worker.values(False, 0, 0)["checkpoint_load_ms_max"])


def test_the_loader_takes_the_newest_announcement_and_survives_a_corrupt_file(harness,
                                                                             tmp_path):
    run = _run(delay_steps=2)
    h = harness(run)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    h.worker.announce(str(tmp_path / "older.pt"))
    h.worker.announce(str(corrupt))                              # only the newest is read
    h.worker.start()
    text = h.wait_log("warning", "checkpoint ")
    assert text.startswith(f"checkpoint {corrupt} not loaded, keeping version -1: "
                           "CheckpointError: ")
    assert h.worker.swap_failures == 1 and h.controller.events == []
    good = _checkpoint(tmp_path, run, version=2, step=40)
    h.worker.announce(str(good))                                 # the loader goes on
    assert h.wait_log("info", "planning with") == f"planning with checkpoint version 2 ({good})"
    assert h.controller.events == ["set_networks"] and h.worker.swaps == 1   # while idle
    warnings = [line for level, line in h.logs if level == "warning"]
    assert warnings == [text] and h.exits == []


def test_any_error_while_loading_keeps_the_old_weights_and_the_loader_alive(harness,
                                                                           monkeypatch):
    """A checksum-valid but malformed payload raised TypeError / ValueError / RuntimeError,
    which the loader did not catch: the loader thread died and took the planner node with
    it."""
    def broken(payload, expected=None):
        raise RuntimeError("Expected a CPUGeneratorImplState of size 5056")

    h = harness()
    monkeypatch.setattr(planner_worker, "load_checkpoint", lambda path: {})
    monkeypatch.setattr(planner_worker, "networks_from_payload", broken)
    h.worker.version = 3
    assert h.worker.load("ckpt.pt") is False                     # returns, does not raise
    assert h.worker.swap_failures == 1 and h.worker._staged is None
    assert [line for line in h.logs if line[0] != "info"] == [
        ("warning", "checkpoint ckpt.pt not loaded, keeping version 3: "
                    "RuntimeError: Expected a CPUGeneratorImplState of size 5056")]


def test_a_checkpoint_of_another_configuration_is_not_swapped_in(harness, tmp_path):
    foreign = _run(task={"max_voltage_v": 8.0})
    path = _checkpoint(tmp_path, foreign, version=7, step=7)
    h = harness()
    assert h.worker.load(str(path)) is False
    assert h.worker.swap_failures == 1 and h.worker._staged is None
    level, text = h.logs[-1]
    assert level == "warning" and "ConfigError" in text \
        and "task.max_voltage_v = 8.0 there, 4.0 here" in text


def test_start_networks_from_a_checkpoint_or_untrained(tmp_path):
    run = _run(delay_steps=2)
    assert start_networks(run, "")[2:] == (-1, 0)
    path = _checkpoint(tmp_path, run, version=4, step=120)
    assert start_networks(run, str(path))[2:] == (4, 120)
    with pytest.raises(ConfigError, match=r"checkpoint = '.*missing.pt': .*no such checkpoint"):
        start_networks(run, str(tmp_path / "missing.pt"))
    foreign = _checkpoint(tmp_path, _run(task={"max_voltage_v": 8.0}), version=1, step=1)
    with pytest.raises(ConfigError, match=r"task.max_voltage_v = 8.0 there, 4.0 here"):
        start_networks(run, str(foreign))


def test_a_worker_from_a_checkpoint_plans_its_noise_from_the_learner_step(tmp_path):
    run = _run(delay_steps=2)
    path = _checkpoint(tmp_path, run, version=3, step=250)
    h = Harness(run, PlannerParams(checkpoint=str(path)))
    assert h.worker.version == 3 and h.controller.training_step() == 250
    assert h.worker.values(False, 0, 0)["checkpoint_version"] == 3


# ---------------------------------------------------------------- choice of d


def _times(*attempts):
    """A fake ``decision_times``: one list of T_i (s) per call, its arguments recorded."""
    calls: list = []
    queue = list(attempts)

    def times(controller, **kwargs):
        calls.append((controller, kwargs))
        return queue.pop(0)

    return times, calls


def test_calibration_picks_d_from_the_measured_times():
    logs: list = []
    run = _run(seed=7)
    times, calls = _times([0.020] * 19 + [0.025])               # p99 ~ 25 ms
    controller = FakeController()
    d = choose_delay(run, controller, 20, 1.5, RecordingLogger(logs), times)
    assert d == 2                                                # int(1.5 x 25 / 20) + 1
    assert calls == [(controller, {"n": 20, "pending_steps": 2, "warmup": 5, "seed": 7})]
    assert logs[0][1].startswith("calibration (Table I), P=500 I=") and ", 20 plans:\n" \
        in logs[0][1]
    assert logs[-1] == ("info", "-> d = H_e,min(1.5 x T_i p99) = 2 (40 ms)")
    times, _ = _times([0.050] * 20)
    assert choose_delay(run, controller, 20, 1.5, RecordingLogger(), times) == 4


def test_calibration_measures_again_after_a_stall_and_refuses_a_horizon_too_short():
    run = _run()
    times, calls = _times([0.5] * 20, [0.01] * 20)               # a stall, then 10 ms
    assert choose_delay(run, None, 20, 1.0, RecordingLogger(), times, pause_s=0.0) == 1
    assert len(calls) == 2
    times, calls = _times([0.5] * 20, [0.4] * 20, [0.3] * 20)
    with pytest.raises(ConfigError, match=r"planner.horizon = 5: below the calibrated d"):
        choose_delay(run, None, 20, 1.0, RecordingLogger(), times, pause_s=0.0)
    assert len(calls) == 3


def test_a_fixed_d_or_td3_measures_nothing():
    logs: list = []
    times, calls = _times()
    assert choose_delay(_run(delay_steps=3), None, 20, 1.5,
                        RecordingLogger(logs), times) == 3
    assert logs == [("info", "d = 3 (fixed by delay_steps)")]
    assert choose_delay(_run(algorithm="td3", delay_steps=1), None, 20, 1.5,
                        RecordingLogger(logs), times) == 1
    assert calls == [] and len(logs) == 1


def test_a_calibrated_worker_warms_up_and_plans_with_the_measured_d(harness):
    times, _ = _times([0.045] * 20)                              # 1.5 x 45 ms -> d = 4
    h = harness(_run(), PlannerParams(calibration_plans=20), times=times)
    assert h.worker.delay_steps == 4 and h.controller.warmups == [4] * 10
    # a compiling warm-up can take minutes: it says so before it starts, and when it ends
    warm = [text for level, text in h.logs if text.startswith("warming up")]
    assert warm == ["warming up at d = 4: 10 throw-away plans (the first compiles the plan "
                    "for this d unless it is cached: about a minute on a 2-core CPU)"]
    assert h.logs[-1][1].startswith("warm-up done in ") and \
        h.logs[-1][1].endswith(" s: planning at d = 4")
    h.worker.start()
    h.worker.on_state(T0, np.zeros(4))
    h.wait_plans(1)
    assert [t for t, _ in h.plans[0][1]] == pytest.approx([0.08, 0.10, 0.12])
    assert h.worker.values(False, 0, 0)["d"] == 4


# ---------------------------------------------------------------- threads


def test_stop_ends_both_threads(harness):
    h = harness()
    h.worker.start()
    h.worker.stop(timeout_s=WAIT_S)
    assert not any(thread.is_alive() for thread in h.worker._threads) and h.exits == []
