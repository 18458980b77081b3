"""Table II figures from episode states, and the strict JSON the reports are written in."""
import json
import math

import numpy as np
import pytest

from rthcp_core.headless.metrics import episode_metrics, report_json, summarise


def _strict_loads(text):
    def refuse(constant):
        raise ValueError(f"non-strict JSON constant {constant}")
    return json.loads(text, parse_constant=refuse)


def test_episode_metrics_time_the_first_upright_tick_and_the_rotor_after_it():
    states = np.zeros((6, 4))
    states[:, 1] = [0.0, 1.0, 2.0, math.pi - 0.2, math.pi, 3 * math.pi]   # upright from tick 3
    states[:, 0] = [0.9, 0.9, 0.9, 0.1, -0.3, 0.2]
    m = episode_metrics(states, 0.02)
    assert m["swing_up_time_s"] == pytest.approx(0.06)
    assert m["rotor_deviation_max_rad"] == pytest.approx(0.3)
    assert m["rotor_deviation_mean_rad"] == pytest.approx(0.2)
    assert m["upright_fraction"] == pytest.approx(0.5)
    never = episode_metrics(np.zeros((5, 4)), 0.02)
    assert math.isinf(never["swing_up_time_s"]) and never["upright_fraction"] == 0.0


def test_reports_are_strict_json_with_null_where_a_figure_does_not_exist():
    failed = summarise([1.2, math.inf, 1.4])            # one episode never swung up
    assert math.isinf(failed["mean"]) and failed["finite_fraction"] == pytest.approx(2 / 3)
    report = {"swing_up_time_s": failed, "loss": math.nan, "steps": np.int64(7),
              "ok": np.bool_(True), "returns": np.array([1.5, 2.5]), "path": object}
    parsed = _strict_loads(report_json(report))
    assert parsed["swing_up_time_s"] == {"mean": None, "std": None,
                                         "finite_fraction": pytest.approx(2 / 3)}
    assert parsed["loss"] is None and parsed["steps"] == 7 and parsed["ok"] is True
    assert parsed["returns"] == [1.5, 2.5] and "object" in parsed["path"]


def test_upright_means_within_0_3_rad_of_pi_either_side_and_the_tolerance_is_honoured():
    from rthcp_core.headless.metrics import swing_up_tick
    states = np.zeros((5, 4))
    states[:, 1] = [0.0, math.pi - 0.35, -math.pi - 0.35, -math.pi + 0.25, math.pi]
    assert swing_up_tick(states) == 3                       # 0.35 away is not upright yet
    assert swing_up_tick(states, tolerance_rad=0.4) == 1
    assert swing_up_tick(states, tolerance_rad=0.25) == 3   # the boundary counts as upright
    assert swing_up_tick(states, tolerance_rad=0.1) == 4


def test_swing_up_time_uses_the_given_period_and_a_failure_is_inf_everywhere():
    states = np.zeros((4, 4))
    states[2:, 1] = math.pi
    assert episode_metrics(states, 0.05)["swing_up_time_s"] == pytest.approx(0.1)
    never = episode_metrics(np.zeros((5, 4)), 0.02)
    assert math.isinf(never["rotor_deviation_max_rad"])      # not 0 rad, the best figure
    assert math.isinf(never["rotor_deviation_mean_rad"])


def test_summarise_gives_mean_and_population_std_and_nan_without_episodes():
    s = summarise([1.0, 2.0, 6.0])
    assert s == {"mean": pytest.approx(3.0), "std": pytest.approx(math.sqrt(14 / 3))}
    empty = summarise([])
    assert math.isnan(empty["mean"]) and math.isnan(empty["std"])


def test_report_json_is_strict_inside_tuples_arrays_numpy_floats_and_keeps_types():
    report = {"pair": (1.0, math.inf), "returns": np.array([np.nan, 2.0]),
              "f32": np.float32(1.5), "f32_inf": np.float32(np.inf), "flag": True,
              np.int64(3): "horizon"}
    parsed = _strict_loads(report_json(report))
    assert parsed["pair"] == [1.0, None] and parsed["returns"] == [None, 2.0]
    assert parsed["f32"] == 1.5 and parsed["f32_inf"] is None
    assert parsed["flag"] is True and parsed["3"] == "horizon"
