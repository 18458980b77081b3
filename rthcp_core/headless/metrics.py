"""Control-quality figures of the paper's Table II, computed from one episode's states."""
from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

UPRIGHT_TOLERANCE_RAD = 0.3   # |alpha| within this of +-pi counts as upright


def _distance_from_upright(alpha: np.ndarray) -> np.ndarray:
    wrapped = np.mod(alpha, 2 * np.pi)          # upright at pi
    return np.abs(wrapped - np.pi)


def swing_up_tick(states: np.ndarray, tolerance_rad: float = UPRIGHT_TOLERANCE_RAD) -> int | None:
    """First tick at which the pendulum is upright, or None if it never gets there."""
    upright = np.flatnonzero(_distance_from_upright(states[:, 1]) <= tolerance_rad)
    return int(upright[0]) if upright.size else None


def episode_metrics(states: np.ndarray, period_s: float) -> dict:
    """Swing-up time (s) and rotor deviation after swing-up (rad): max and mean |theta|.

    Both are +inf when the pendulum never reaches upright (as the paper reports RT-PETS);
    the JSON reports write that as null (``report_json``).
    """
    tick = swing_up_tick(states)
    if tick is None:
        return {"swing_up_time_s": math.inf, "rotor_deviation_max_rad": math.inf,
                "rotor_deviation_mean_rad": math.inf, "upright_fraction": 0.0}
    after = np.abs(states[tick:, 0])
    upright = _distance_from_upright(states[:, 1]) <= UPRIGHT_TOLERANCE_RAD
    return {"swing_up_time_s": tick * period_s,
            "rotor_deviation_max_rad": float(after.max()),
            "rotor_deviation_mean_rad": float(after.mean()),
            "upright_fraction": float(upright.mean())}


def summarise(values) -> dict:
    """Mean and std that stay honest about failures: inf if any episode never swung up."""
    array = np.asarray(values, dtype=float)
    if array.size == 0:
        return {"mean": math.nan, "std": math.nan}
    if not np.isfinite(array).all():
        return {"mean": math.inf, "std": math.inf,
                "finite_fraction": float(np.isfinite(array).mean())}
    return {"mean": float(array.mean()), "std": float(array.std())}


def _strict(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, np.ndarray):
        return _strict(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def report_json(report: Any) -> str:
    """A report (summary.json, evaluation.json) as strict JSON: a figure that does not exist
    (inf for a policy that never swings up, NaN before any update) is null, so jq and
    JavaScript read the files too; ``finite_fraction`` says how many episodes it covers."""
    return json.dumps(_strict(report), indent=2, allow_nan=False, default=str)
