"""Rolling statistics and the value format of the nodes' /diagnostics key-value pairs."""
from __future__ import annotations

import math
from collections import deque
from typing import Any, Mapping

import numpy as np


class Rolling:
    """The last ``window`` values of a measurement and their percentiles (for /diagnostics)."""

    def __init__(self, window: int = 20000) -> None:
        self._values: deque[float] = deque(maxlen=window)

    def add(self, value: float) -> None:
        self._values.append(float(value))

    def percentile(self, q: float) -> float:
        return float(np.percentile(self._values, q)) if self._values else math.nan

    def max(self) -> float:
        return max(self._values) if self._values else math.nan


class TickJitter:
    """Tick period deviation |t_k - t_{k-1} - dt| of a periodic loop, in seconds."""

    def __init__(self, period_s: float, window: int = 15000) -> None:
        self.period_s = period_s
        self.deviation_s = Rolling(window)
        self.overruns = 0            # periods longer than 2 dt (a tick was effectively missed)
        self._last: float | None = None

    def tick(self, now_s: float) -> None:
        if self._last is not None:
            period = now_s - self._last
            self.deviation_s.add(abs(period - self.period_s))
            self.overruns += period > 2.0 * self.period_s
        self._last = now_s


def format_value(value: Any) -> str:
    """A /diagnostics KeyValue string: ints plain, floats with 4 significant digits."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.4g}"
    return str(value)


def diagnostic_values(values: Mapping[str, Any]) -> list[tuple[str, str]]:
    return [(str(k), format_value(v)) for k, v in values.items()]
