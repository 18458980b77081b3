"""rthcp_core.graph.diagnostics: /diagnostics value format, its parsing, rolling statistics."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest

from rthcp_core.graph.diagnostics import (TickJitter, diagnostic_values, format_value, parse_status,
                                          parse_value, status_node)

DT = 0.02

#: one status of each kind of value the nodes publish (rthcp_ros.*_node values()): counters,
#: numpy counts and statistics, flags, names and paths, empty text, None (a serial link
#: before its handshake), NaN (no sample yet) and the infinities
PUBLISHED = {
    "ticks": 1250, "episode": 0, "gaps": 0, "d": 4, "big_counter": 2 ** 60 + 1,
    "negative": -3, "np_count": np.int64(17), "checkpoint_version": -1,
    "jitter_ms_p99": 0.1234, "t_i_ms_p50": 48.75, "update_s": 1.5e6, "tiny": 2.5e-07,
    "np_float": np.float32(2.5), "np_double": np.float64(-0.0625), "noise_std": 0.0,
    "whole_float": 3.0, "last_return": math.nan, "outage_s": math.inf, "floor": -math.inf,
    "realtime": False, "compiled": True, "serial_connected": True,
    "backend": "sim", "phase": "episode", "safety_tripped": "none", "compile_error": "",
    "bag": "/tmp/runs/demo/bags/rthcp_20250101_120000", "current_split": "run_0.mcap",
    "serial_firmware": "rthcp-c-pty 0.1.0 (protocol 1)", "serial_last_fault": None,
    "serial_outage_cause": "[Errno 5] Input/output error",
}


def _same(parsed, value) -> bool:
    """Equal and of the same kind: a flag a flag, an int an int, NaN NaN; a float that the
    format made whole may come back as the equal int."""
    if isinstance(value, (bool, np.bool_)):
        return parsed is bool(value)
    if value is None or isinstance(value, str):
        return parsed == value and type(parsed) is type(value)
    if isinstance(value, (int, np.integer)):
        return type(parsed) is int and parsed == int(value)
    value = float(value)
    if math.isnan(value):
        return isinstance(parsed, float) and math.isnan(parsed)
    return isinstance(parsed, (int, float)) and not isinstance(parsed, bool) \
        and parsed == value


def test_diagnostic_value_formatting():
    assert format_value(3) == "3" and format_value(True) == "true"
    assert format_value(0.000123456) == "0.0001235" and format_value(math.nan) == "nan"
    assert format_value(np.float32(2.5)) == "2.5" and format_value("x") == "x"
    assert diagnostic_values({"gaps": 0, "t": 1.5}) == [("gaps", "0"), ("t", "1.5")]


def test_every_published_value_parses_back_to_the_same_value():
    pairs = diagnostic_values(PUBLISHED)
    node, values = parse_status("rthcp/bridge", pairs)
    assert node == "bridge" and list(values) == list(PUBLISHED)
    wrong = {key: (values[key], value) for key, value in PUBLISHED.items()
             if not _same(values[key], value)}
    assert not wrong, wrong
    assert values["big_counter"] == 2 ** 60 + 1            # exact: not through a float
    assert values["tiny"] == 2.5e-07 and isinstance(values["update_s"], float)


def test_floats_parse_back_as_published_with_four_significant_digits():
    rng = random.Random(7)
    for _ in range(2000):
        value = rng.uniform(-1.0, 1.0) * 10.0 ** rng.randint(-9, 12)
        text = format_value(value)
        parsed = parse_value(text)
        assert parsed == float(f"{value:.4g}"), (value, text, parsed)
        assert parsed == pytest.approx(value, rel=5e-4, abs=0.0)
        assert parse_value(format_value(parsed)) == parsed          # stable from then on
    for _ in range(500):
        count = rng.randint(-2 ** 70, 2 ** 70)
        assert parse_value(format_value(count)) == count
        assert type(parse_value(format_value(np.int64(count % 2 ** 62)))) is int


def test_parse_value_inverts_the_diagnostics_formatting():
    pairs = diagnostic_values({"ticks": 1250, "p99": 51.23456, "ok": True, "off": False,
                               "ret": float("nan"), "phase": "episode", "big": 1.5e6})
    _, values = parse_status("rthcp/bridge", pairs)
    assert values["ticks"] == 1250 and isinstance(values["ticks"], int)
    assert values["p99"] == pytest.approx(51.23)
    assert values["ok"] is True and values["off"] is False
    assert values["ret"] != values["ret"]          # nan
    assert values["phase"] == "episode" and values["big"] == pytest.approx(1.5e6)
    assert parse_value("1e+03") == 1000.0 and isinstance(parse_value("1e+03"), float)


def test_text_that_is_no_number_stays_text():
    for text in ("", "none", "streaming", "1.2.3", "run_0.mcap", "True", "12 ms", "0x1f"):
        assert parse_value(text) == text and isinstance(parse_value(text), str)
    assert parse_value("-7") == -7 and parse_value("+7") == 7
    assert parse_value("-inf") == -math.inf and parse_value("inf") == math.inf
    assert status_node("rthcp/recorder") == "recorder" and status_node("planner") == "planner"


def test_tick_jitter_measures_period_deviation():
    jitter = TickJitter(DT)
    for t in (0.0, 0.020, 0.041, 0.060, 0.130):
        jitter.tick(t)
    assert jitter.deviation_s.max() == pytest.approx(0.05)
    assert jitter.overruns == 1
