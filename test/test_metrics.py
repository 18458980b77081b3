"""Table II figures from episode states, and the strict JSON the reports are written in."""
import json
import math

import numpy as np
import pytest

from rthcp_core.metrics import episode_metrics, report_json, summarise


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
