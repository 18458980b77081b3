"""Calibration: the H_e,min formula and the shape of the inference-time table / bench dict."""
from __future__ import annotations

import json

import pytest

from rthcp_core.calibrate import (bench_plan, calibrated_delay, format_table, he_min,
                                  measure_inference_time)
from rthcp_core.config import ConfigError, FurutaParams, ModelConfig, PlannerConfig, TaskConfig, TD3Config
from rthcp_core.model import make_model
from rthcp_core.planner import HybridPlanner
from rthcp_core.td3 import TD3Agent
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
                "ratio_p99"):
        assert out[key] > 0
    assert out["ratio"] == pytest.approx(out["p99_ms"] / out["floor_ms"])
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
