"""Calibration: the H_e,min formula and the shape of the inference-time table / bench dict."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from rthcp_core.agent.model import make_model
from rthcp_core.agent.planner import HybridPlanner
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.config import (ConfigError, FurutaParams, ModelConfig, PlannerConfig, TaskConfig,
                               TD3Config)
from rthcp_core.headless.calibrate import (bench_plan, calibrated_delay, decision_times,
                                           format_table, he_min, measure_inference_time, table_row)
from rthcp_core.validation import InvalidInput

TINY = PlannerConfig(population=16, policy_samples=4, iterations=2, horizon=3, elites=4,
                     torch_compile=False)
TINY_NETS = TD3Config(hidden_sizes=[8, 8])


@pytest.mark.parametrize("t_i_ms, expected", [
    (36.0, 2), (12.0, 1), (40.0, 3), (0.0, 1), (19.999, 1), (20.0, 2), (60.0, 4),
    (156.0, 8), (47.0, 3), (16.0, 1)])             # the last three: the paper's Table I
def test_he_min_is_int_of_ti_over_dt_plus_one(t_i_ms, expected) -> None:
    assert he_min(t_i_ms / 1e3, 0.02) == expected


@pytest.mark.parametrize("t_i_s, period_s", [(-0.001, 0.02), (float("nan"), 0.02),
                                             (0.01, 0.0), (0.01, float("inf"))])
def test_he_min_refuses_bad_times(t_i_s, period_s) -> None:
    with pytest.raises(InvalidInput):
        he_min(t_i_s, period_s)


def test_he_min_takes_numpy_numbers_and_refuses_a_bool() -> None:
    assert he_min(np.percentile(np.array([0.036]), 99), np.float32(0.02)) == 2
    assert he_min(np.float32(0.036), 0.02) == 2
    with pytest.raises(InvalidInput, match="t_i_s = True"):
        he_min(True, 0.02)


def _tiny_planner() -> HybridPlanner:
    task = TaskConfig()
    model = make_model(ModelConfig(), FurutaParams(), task, seed=0)
    return HybridPlanner(model, TD3Agent(TINY_NETS, 0), TINY, task, seed=0)


def test_table_rows_one_per_horizon() -> None:
    updates = []
    rows = measure_inference_time(_tiny_planner(), horizons=(1, 3), n=5, period_s=0.02,
                                  warmup=1, update=lambda: updates.append(1))
    assert [r["horizon"] for r in rows] == [1, 3]
    assert len(updates) == 2 * (5 + 1)                      # timed with every decision
    for r in rows:
        assert 0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
        assert r["std_ms"] >= 0 and r["n"] == 5 and r["update_included"]
        assert r["delay"] == pytest.approx(r["mean_ms"] / 20.0)
        assert r["he_min"] == he_min(r["p99_ms"] / 1e3, 0.02)
        assert r["he_min_mean"] == he_min(r["mean_ms"] / 1e3, 0.02)
    text = format_table(rows)
    assert len(text.splitlines()) == 3 and "H_e,min" in text


def test_table_accepts_a_factory_and_refuses_bad_horizons() -> None:
    seen = []

    def factory(horizon: int) -> HybridPlanner:
        seen.append(horizon)
        return _tiny_planner()

    measure_inference_time(factory, horizons=(2,), n=2, warmup=0)
    assert seen == [2]
    with pytest.raises(InvalidInput, match="horizon"):
        measure_inference_time(_tiny_planner(), horizons=(0,), n=2)


def test_bench_plan_dict_is_json_and_consistent() -> None:
    out = bench_plan(TINY, td3_cfg=TINY_NETS, n=6, warmup=2)
    json.dumps(out)
    for key in ("p50_ms", "p99_ms", "floor_ms", "floor_p99_ms", "ratio", "ratio_p50",
                "ratio_p99", "cpu_p50_ms", "cpu_p99_ms", "floor_cpu_ms", "cpu_ratio"):
        assert out[key] > 0
    assert out["ratio"] == pytest.approx(out["p99_ms"] / out["floor_ms"])
    assert out["cpu_ratio"] == pytest.approx(out["cpu_p99_ms"] / out["floor_cpu_ms"])
    # one thread: the calls cannot use more CPU time than they take
    assert out["cpu_p50_ms"] <= out["p50_ms"] + 0.05
    assert (out["dtype"], out["threads"], out["population"], out["horizon"]) == \
        ("float32", 1, 16, 3)
    assert out["n"] == 6 and out["hidden_sizes"] == [8, 8] and not out["torch_compile"]


def _measurements(*p99s_ms):
    rows = iter([{"p99_ms": p} for p in p99s_ms])
    return lambda: next(rows)


def test_a_calibration_spoilt_by_one_stall_is_measured_again():
    # 126 ms p99 (one stall in 50 plans) -> d = 10 > H^p = 5: measured again, 15 ms -> d = 2
    d, rows = calibrated_delay(_measurements(126.0, 15.0, 11.0), horizon=5, period_s=0.02,
                               margin=1.5)
    assert d == 2 and [r["p99_ms"] for r in rows] == [126.0, 15.0]
    d, rows = calibrated_delay(_measurements(15.0), horizon=5, period_s=0.02)
    assert d == 1 and len(rows) == 1                 # a d the horizon covers: measured once


def test_a_machine_too_slow_in_every_calibration_is_refused_naming_the_horizon():
    with pytest.raises(ConfigError, match=r"planner.horizon = 5: below the calibrated d = 7 "
                                          r"in all 3 calibrations \(T_i p99 300.0, 200.0, 130.0"):
        calibrated_delay(_measurements(300.0, 200.0, 130.0), horizon=5, period_s=0.02)
    with pytest.raises(InvalidInput, match="attempts"):
        calibrated_delay(_measurements(1.0), horizon=5, period_s=0.02, attempts=0)


@pytest.mark.parametrize("t_i_s, period_s, expected", [(0.58, 0.02, 30), (0.145, 0.005, 30)])
def test_he_min_counts_exact_multiples_that_float_division_lands_just_below(
        t_i_s, period_s, expected) -> None:
    assert t_i_s / period_s < expected - 1            # 28.999... in floats
    assert he_min(t_i_s, period_s) == expected


# ------------------------------------------------ the timing loops, on a scripted clock

class _Clock:
    """perf_counter (and the thread's CPU clock) that move only when the fake work says so
    (milliseconds); a stall moves the wall clock alone, as a core taken away does."""

    def __init__(self) -> None:
        self.now_s = self.cpu_s = 0.0
        self.slept_s: list[float] = []

    def perf_counter(self) -> float:
        return self.now_s

    def thread_time(self) -> float:
        return self.cpu_s

    def advance(self, ms: float) -> None:
        self.now_s += ms / 1e3
        self.cpu_s += ms / 1e3

    def stall(self, ms: float) -> None:
        self.now_s += ms / 1e3

    def sleep(self, seconds: float) -> None:
        self.slept_s.append(seconds)


#: 100 timed plans: 94 of 10 ms, 5 of 45 ms, 1 of 150 ms (the update adds 2 ms to each)
_PLAN_MS = [10.0] * 47 + [45.0] * 5 + [10.0] * 47 + [150.0]


class _ScriptedPlanner:
    compiled, compile_error = False, None

    def __init__(self, clock: _Clock, warmup: int, plan_ms) -> None:
        self.clock, self.warmup_plans, self.plan_ms = clock, warmup, list(plan_ms)
        self.warmed, self.pending_sizes, self.states, self.calls = [], [], [], 0

    def warmup(self, pending_steps: int) -> None:
        self.warmed.append(pending_steps)

    def plan(self, state, pending):
        self.states.append(list(state))
        self.pending_sizes.append(len(pending))
        # warm-up plans are slow (compilation) and must not enter the statistics
        self.clock.advance(500.0 if self.calls < self.warmup_plans
                           else self.plan_ms[self.calls - self.warmup_plans])
        self.calls += 1


def test_table_row_statistics_on_known_times(monkeypatch) -> None:
    import numpy as np

    from rthcp_core.headless import calibrate
    clock = _Clock()
    monkeypatch.setattr(calibrate, "time", clock)
    made = []

    def factory(horizon: int) -> _ScriptedPlanner:
        made.append(_ScriptedPlanner(clock, 5, _PLAN_MS))
        return made[-1]

    (row,) = measure_inference_time(factory, horizons=(4,), n=100, period_s=0.02,
                                    pending_steps=3, warmup=5,
                                    update=lambda: clock.advance(2.0), seed=1)
    times_ms = np.array(_PLAN_MS) + 2.0
    assert row["mean_ms"] == pytest.approx(times_ms.mean())
    assert row["std_ms"] == pytest.approx(times_ms.std())
    assert row["p50_ms"] == pytest.approx(12.0)
    assert row["p99_ms"] == pytest.approx(np.percentile(times_ms, 99))   # 47 + 1.05 ms
    assert row["max_ms"] == pytest.approx(152.0)
    assert row["he_min"] == 3 and row["he_min_mean"] == 1       # 48.05 ms vs 15.15 ms
    planner = made[0]
    assert planner.warmed == [3] and set(planner.pending_sizes) == {3}
    with pytest.raises(InvalidInput, match="n = 0"):
        measure_inference_time(factory, horizons=(4,), n=0)
    # the plan inputs follow the seed
    again = _ScriptedPlanner(clock, 5, _PLAN_MS)
    other = _ScriptedPlanner(clock, 5, _PLAN_MS)
    measure_inference_time(lambda h: again, horizons=(4,), n=100, warmup=5, seed=1)
    measure_inference_time(lambda h: other, horizons=(4,), n=100, warmup=5, seed=2)
    assert again.states == planner.states and other.states != planner.states


def test_bench_plan_times_planner_and_floor_apart_with_the_plan_settings(monkeypatch) -> None:
    import dataclasses

    import torch

    from rthcp_core.headless import calibrate
    clock, floors, threads = _Clock(), [], []
    warmup, n = 3, 8

    class Planner(_ScriptedPlanner):
        def __init__(self, model, agent, cfg, task, seed) -> None:
            super().__init__(clock, warmup, [3.0] * n)

        def plan(self, state, pending):
            threads.append(torch.get_num_threads())
            super().plan(state, pending)
            if self.calls == warmup + n:        # the last timed plan: the core taken away
                clock.stall(40.0)

    def floor(agent, feats, iterations, bfloat16):
        floors.append((feats.shape[0], iterations, bfloat16))
        clock.advance(200.0 if len(floors) <= warmup else 1.0)

    monkeypatch.setattr(calibrate, "time", clock)
    monkeypatch.setattr(calibrate, "HybridPlanner", Planner)
    monkeypatch.setattr(calibrate, "_floor", floor)
    cfg = dataclasses.replace(TINY, dtype="bfloat16", iterations=4, threads=1)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        out = bench_plan(cfg, td3_cfg=TINY_NETS, n=n, warmup=warmup)
        assert torch.get_num_threads() == 2                  # the caller's threads are back
    finally:
        torch.set_num_threads(before)
    assert threads == [1] * (n + warmup)                     # the planner ran on cfg.threads
    assert floors == [(16, 4, True)] * (n + warmup)
    assert out["p50_ms"] == pytest.approx(3.0) and out["max_ms"] == pytest.approx(43.0)
    assert out["p99_ms"] > 30.0                     # the stall is in the wall-clock tail
    assert out["floor_ms"] == out["floor_p99_ms"] == pytest.approx(1.0)
    assert out["ratio"] == pytest.approx(out["p99_ms"])
    # ... and not on the CPU clock
    assert out["cpu_p50_ms"] == out["cpu_p99_ms"] == pytest.approx(3.0)
    assert out["floor_cpu_ms"] == pytest.approx(1.0) and out["cpu_ratio"] == pytest.approx(3.0)


def test_calibration_accepts_d_equal_to_the_horizon_and_pauses_between_attempts(
        monkeypatch) -> None:
    from rthcp_core.headless import calibrate
    clock = _Clock()
    monkeypatch.setattr(calibrate, "time", clock)
    d, rows = calibrated_delay(_measurements(90.0), horizon=5, period_s=0.02, pause_s=2.0)
    assert d == 5 and len(rows) == 1 and clock.slept_s == []        # 90 ms -> d = 5 = H^p
    d, rows = calibrated_delay(_measurements(300.0, 200.0, 15.0), horizon=5, period_s=0.02,
                               pause_s=2.0)
    assert d == 1 and clock.slept_s == [2.0, 2.0]


def test_refusal_names_the_smallest_d_of_all_attempts():
    with pytest.raises(ConfigError, match=r"calibrated d = 7 in all 3"):
        calibrated_delay(_measurements(130.0, 300.0, 200.0), horizon=5, period_s=0.02)


class _ScriptedController:
    """A controller (decide / reset) on the scripted clock: what the trainer and node time."""

    def __init__(self, clock: _Clock, warmup: int, plan_ms) -> None:
        self.planner = _ScriptedPlanner(clock, warmup, plan_ms)
        self.explore, self.resets = [], 0

    def decide(self, state, pending, explore):
        self.explore.append(explore)
        self.planner.plan(state, pending)

    def reset(self) -> None:
        self.resets += 1


def test_decision_times_is_the_timing_loop_of_table_one(monkeypatch) -> None:
    """The trainer's and the planner node's T_i (decision_times on their controller) and a
    Table I row time the same decisions: same plan inputs for a seed, warm-up untimed."""
    from rthcp_core.headless import calibrate
    clock = _Clock()
    monkeypatch.setattr(calibrate, "time", clock)
    controller = _ScriptedController(clock, 5, _PLAN_MS)
    times = decision_times(controller, n=100, pending_steps=3, warmup=5, seed=1)
    assert times == pytest.approx([ms / 1e3 for ms in _PLAN_MS])
    assert set(controller.explore) == {False}                     # never explores
    assert set(controller.planner.pending_sizes) == {3}
    assert controller.resets == 1          # no warm start from a random state is left over
    planner = _ScriptedPlanner(clock, 5, _PLAN_MS)
    (row,) = measure_inference_time(lambda h: planner, horizons=(4,), n=100, pending_steps=3,
                                    warmup=5, seed=1)
    assert planner.states == controller.planner.states
    expected = table_row(times, 4, 0.02)
    assert row.keys() == expected.keys()
    assert row == pytest.approx(expected)            # the scripted clock's float sums differ
    assert row["n"] == 100 and row["he_min"] == 3 and not row["update_included"]
    updates = []
    timed = decision_times(_ScriptedController(clock, 0, [1.0] * 4), n=4, pending_steps=0,
                           warmup=0, update=lambda: updates.append(clock.advance(2.0)))
    assert timed == pytest.approx([0.003] * 4) and len(updates) == 4


@pytest.mark.parametrize("kwargs, name", [({"n": 0}, "n = 0"), ({"warmup": -1}, "warmup = -1"),
                                          ({"pending_steps": -2}, "pending_steps = -2"),
                                          ({"n": True}, "n = True")])
def test_decision_times_refuses_bad_counts_naming_them(kwargs, name) -> None:
    args = {"n": 2, "pending_steps": 1, **kwargs}
    with pytest.raises(InvalidInput, match=name):
        decision_times(_ScriptedController(_Clock(), 0, [1.0] * 2), **args)
    with pytest.raises(InvalidInput, match="times_s: empty"):
        table_row([], 4, 0.02)


def test_bench_plan_reports_an_eager_fallback_not_the_compile_it_asked_for(monkeypatch) -> None:
    """A compile that fails falls back to eager planning: the figures are eager ones, so the
    JSON must not say torch_compile true."""
    import rthcp_core.agent.planner as planner_module

    def broken_kernel():
        def kernel(*args, **kwargs):
            raise RuntimeError("no C++ compiler")
        return kernel

    monkeypatch.setattr(planner_module, "compiled_kernel", broken_kernel)
    cfg = dataclasses.replace(TINY, torch_compile=True)
    out = bench_plan(cfg, td3_cfg=TINY_NETS, n=3, warmup=1)
    assert out["torch_compile"] is False
    assert "no C++ compiler" in out["compile_error"]
