"""`make demo` (the live graph): the pure parts (live state, progress line, summary) and the
whole demo as real processes for about 25 s of control. The /diagnostics parsing they rest on
is tested in test/graph/test_diagnostics.py, the process handling in test_launcher.py."""
from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest

from rthcp_core.graph.diagnostics import diagnostic_values
from rthcp_ros.demo_graph import (DOMAIN_RANGE, LiveState, main, node_params, pick_domain_id,
                                  plot_learning_curve, progress_line, read_episode_rows, summarize,
                                  summary_text)
from rthcp_ros.launcher import summary_from_log

from harness import REPO, new_domain_id


def _status(node: str, **values):
    return f"rthcp/{node}", diagnostic_values(values)


def test_live_state_attributes_bridge_returns_to_train_and_eval_episodes():
    live = LiveState()
    assert not live.started
    live.on_episode('{"event":"start","episode":0,"tick":0,"stamp_ns":1,"evaluation":false}')
    assert live.started
    live.on_status(*_status("bridge", episode=0, last_return=float("nan"), ticks=10))
    assert live.last_return == {}
    live.on_episode('{"event":"end","episode":0,"tick":500,"stamp_ns":2,"evaluation":false}')
    live.on_episode('{"event":"start","episode":1,"tick":501,"stamp_ns":3,"evaluation":true}')
    live.on_status(*_status("bridge", episode=1, last_return=42.5, ticks=501))
    live.on_status(*_status("bridge", episode=1, last_return=42.5, ticks=540))   # same one
    live.on_episode('{"event":"end","episode":1,"tick":900,"stamp_ns":4,"evaluation":true}')
    live.on_status(*_status("bridge", episode=2, last_return=120.0, ticks=901))
    assert live.last_return == {"train": 42.5, "eval": 120.0}
    assert live.best_eval_return == 120.0 and live.returns_seen == 2
    live.on_episode("not json")                                         # ignored
    live.on_episode("[" * 30_000 + "]" * 30_000)           # too deep for json: ignored too
    assert live.kinds == {0: "train", 1: "eval"}


def test_live_state_takes_parsed_values_as_the_probe_hands_them():
    live, parsed = LiveState(), LiveState()
    live.on_status(*_status("bridge", episode=1, last_return=42.5, ticks=501))
    parsed.on_values("bridge", {"episode": 1, "last_return": 42.5, "ticks": 501})
    assert live.diagnostics == parsed.diagnostics == {
        "bridge": {"episode": 1, "last_return": 42.5, "ticks": 501}}
    assert live.last_return == parsed.last_return == {"train": 42.5}
    assert parsed.returns_seen == 1 and parsed.value("bridge", "ticks") == 501


def test_the_demo_picks_its_domain_in_its_range():
    low, high = DOMAIN_RANGE
    picked = {pick_domain_id(random.Random(seed)) for seed in range(5)}
    assert all(low <= d <= high for d in picked) and len(picked) > 1, picked


def test_progress_line_shows_every_field_and_fits_the_width():
    live = LiveState()
    empty = progress_line(3.0, live)
    assert empty.startswith("[ 0:03] episode -") and "gaps -" in empty and "ckpt v? (planning v?)" in empty
    live.on_status(*_status("bridge", episode=7, last_return=float("nan")))
    live.on_status(*_status("planner", t_i_ms_p99=48.7, d=4, checkpoint_version=1))
    live.on_status(*_status("executor", gaps=3))
    live.on_status(*_status("learner", real_transitions=2100, td3_updates=1100,
                            checkpoint_version=2))
    live.last_return.update(train=88.21, eval=301.0)
    line = progress_line(125.0, live)
    assert line == ("[ 2:05] episode 7 | return train 88.2 eval 301.0 | T_i p99 48.7 ms d 4 "
                    "| gaps 3 | learner 2100 tr 1100 upd ckpt v2 (planning v1)")
    short = progress_line(125.0, live, width=40)
    assert len(short) == 40 and short.endswith("~")


def test_summary_prefers_node_summaries_and_counts_only_this_runs_episodes(tmp_path):
    csv_path = tmp_path / "episodes.csv"
    csv_path.write_text(
        "episode,evaluation,terminated,transitions,return,step,version,wall_s\n"
        "0,0,0,500,10.0,500,1,5.0\n"          # an earlier run
        "4,1,0,500,250.0,2500,9,50.0\n"       # an earlier run
        "0,0,1,120,30.5,2620,10,3.0\n"
        "4,1,0,500,80.0,3120,11,9.0\n"
        "5,0,0,5")                            # cut by a crash
    rows = read_episode_rows(csv_path)
    assert [r["return"] for r in rows] == [10.0, 250.0, 30.5, 80.0]
    live = LiveState()
    live.on_status(*_status("executor", gaps=2, max_consecutive_gaps=1))
    live.on_status(*_status("learner", td3_updates=77, splits_behind=3, splits_behind_max=5))
    final = {"bridge": {"ticks": 1300, "episodes_done": 2, "jitter_ms_p99": 0.2},
             "executor": {"gaps": 5, "max_consecutive_gaps": 2},
             "planner": {"d": 4, "t_i_ms_p99": 50.0, "t_i_ms_p50": 30.0}}
    summary = summarize(final, rows, live, rows_before=2)
    assert summary["ticks"] == 1300 and summary["episodes"] == 2
    assert summary["gaps"] == 5 and summary["t_i_ms_p99"] == 50.0 and summary["d"] == 4
    lr = summary["learner"]
    assert lr["episodes_learned"] == 2 and lr["episodes_learned_total"] == 4
    assert lr["eval_return_best"] == 80.0 and lr["eval_return_best_total"] == 250.0
    assert lr["train_return_last"] == 30.5
    assert lr["td3_updates"] == 77                     # no SUMMARY: last diagnostics
    assert lr["splits_behind"] == 3 and lr["splits_behind_max"] == 5
    text = summary_text(summary)
    assert "3 splits not yet learned at the stop (at most 5)" in text
    assert "ticks 1300, episodes 2" in text and "gaps 5" in text and "T_i p50/p99 30.0/50.0" in text
    assert summary_from_log("x\nSUMMARY {\"a\": 1}\nSUMMARY {\"a\": 2}\n") == {"a": 2}
    assert summary_from_log("no summary") is None
    png = plot_learning_curve(rows, tmp_path / "curve.png")
    assert png.stat().st_size > 1000
    assert plot_learning_curve([], tmp_path / "empty.png").exists()


@pytest.mark.parametrize("args, message", [(["--minutes", "0"], "--minutes '0'"),
                                           (["--minutes", "nan"], "--minutes 'nan'"),
                                           (["--domain-id", "300"], "--domain-id 300")])
def test_bad_arguments_are_refused_naming_them(args, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_a_run_config_goes_to_every_node_that_takes_one_and_a_bad_one_is_refused_first(
        tmp_path, capsys):
    good = tmp_path / "filter.yaml"
    good.write_text("task:\n  velocity_estimate: filter\n")
    params = node_params(tmp_path / "out", "bag", None, good)
    for node in ("bridge", "executor", "planner", "learner"):
        assert f"run_config:={good.resolve()}" in params[node], params[node]
    assert not any(p.startswith("run_config") for p in params["recorder"])
    assert not any(p.startswith("run_config") for p in node_params(tmp_path, "b", None)["bridge"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("task:\n  velocity_estimate: kalman\n")
    for path, message in ((bad, "velocity_estimate = 'kalman'"), (tmp_path / "none.yaml",
                                                                   "not found")):
        with pytest.raises(SystemExit) as exc:
            main(["--run-config", str(path)])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and f"--run-config {str(path)!r}" in err and message in err


def test_demo_runs_the_graph_and_leaves_a_closed_bag_a_curve_and_a_summary(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "rthcp_ros.demo_graph", "--output", str(out),
                           "--minutes", "0.4", "--domain-id", str(new_domain_id())],
                          cwd=REPO, capture_output=True, text=True, timeout=400)
    print(proc.stdout[-3000:])
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert Path(summary["learning_curve"]).stat().st_size > 1000
    assert summary["nodes_failed"] == [] and set(summary["exit_codes"].values()) == {0}
    assert summary["control_s"] >= 24 and summary["ticks"] > 0.5 * 24 / 0.02, summary
    assert isinstance(summary["gaps"], int) and summary["t_i_ms_p99"] > 0   # reported, any value
    assert summary["recorder"]["dropped"] == 0
    assert f"bag            : {summary['bag']}" in proc.stdout

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([Path(summary["bag"])],
                   default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        states = [c for c in reader.connections if c.topic == "/furuta/joint_states"]
        count = sum(1 for _ in reader.messages(connections=states))
    assert count == summary["ticks"], (count, summary)       # every tick is in the closed bag
    assert (out / "logs" / "bridge.log").exists() and (out / "checkpoints").is_dir()
