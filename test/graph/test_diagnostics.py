"""rthcp_core.graph.diagnostics: /diagnostics value format and rolling statistics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rthcp_core.graph.diagnostics import TickJitter, diagnostic_values, format_value

DT = 0.02


def test_diagnostic_value_formatting():
    assert format_value(3) == "3" and format_value(True) == "true"
    assert format_value(0.000123456) == "0.0001235" and format_value(math.nan) == "nan"
    assert format_value(np.float32(2.5)) == "2.5" and format_value("x") == "x"
    assert diagnostic_values({"gaps": 0, "t": 1.5}) == [("gaps", "0"), ("t", "1.5")]


def test_tick_jitter_measures_period_deviation():
    jitter = TickJitter(DT)
    for t in (0.0, 0.020, 0.041, 0.060, 0.130):
        jitter.tick(t)
    assert jitter.deviation_s.max() == pytest.approx(0.05)
    assert jitter.overruns == 1
