"""Rolling statistics and the value format of the nodes' /diagnostics key-value pairs.

A DiagnosticStatus carries its values as strings. ``format_value`` writes them (the nodes,
through ``rthcp_ros.common.Diagnostics``); ``parse_value`` reads them back (the demo's
progress line, the test probe), so the two directions of the format live side by side.
"""
from __future__ import annotations

import math
import re
from collections import deque
from typing import Any, Iterable, Mapping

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
    """A /diagnostics KeyValue string: ints plain, floats with 4 significant digits, flags as
    ``true``/``false``, anything else (names, paths, None) as ``str`` writes it."""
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
    """``{key: value}`` -> the (key, text) pairs of a DiagnosticStatus, in the dict's order."""
    return [(str(k), format_value(v)) for k, v in values.items()]


_INTEGER = re.compile(r"[+-]?[0-9]+")


def parse_value(text: str) -> Any:
    """A /diagnostics KeyValue string -> the Python value ``format_value`` wrote.

    ``true``/``false`` are flags and ``None`` is None; digits alone are an int (read as an
    int, so counters past 2**53 stay exact); anything else ``float`` accepts is a float (a
    float the 4 digits make whole, ``3.0`` -> ``"3"``, comes back as the equal int);
    everything else is the text itself.
    """
    if text == "true":
        return True
    if text == "false":
        return False
    if text == "None":
        return None
    if _INTEGER.fullmatch(text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def status_node(name: str) -> str:
    """A DiagnosticStatus name (``rthcp/planner``) -> the node's name (``planner``)."""
    return name.split("/")[-1]


def parse_status(name: str, pairs: Iterable[tuple[str, str]]) -> tuple[str, dict[str, Any]]:
    """``("rthcp/planner", [(key, text), ...])`` -> ``("planner", {key: parsed value})``."""
    return status_node(name), {key: parse_value(value) for key, value in pairs}
