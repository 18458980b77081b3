"""The `rthcp` command line: flags reach what they configure."""
from rthcp_core.headless import calibrate, cli


def test_bench_plan_passes_its_seed_on(monkeypatch, capsys):
    seen = {}

    def fake_bench_plan(cfg, **kwargs):
        seen.update(kwargs)
        return {"p99_ms": 1.0}

    monkeypatch.setattr(calibrate, "bench_plan", fake_bench_plan)
    assert cli.main(["bench", "plan", "--seed", "7", "--n", "3"]) == 0
    assert seen["seed"] == 7 and seen["n"] == 3
    assert '"p99_ms": 1.0' in capsys.readouterr().out


def test_demo_writes_to_demo_headless_not_the_live_demos_directory(monkeypatch):
    # runs/demo holds `make demo`'s bags and checkpoints; a fresh headless demo there would
    # move them to previous/ and the live demo would no longer resume
    from pathlib import Path

    from rthcp_core.headless import demo
    seen = {}
    monkeypatch.setattr(demo, "run_demo",
                        lambda output, quick=False: seen.update(output=output) or 0)
    assert cli.main(["demo"]) == 0
    assert seen["output"] == Path("runs/demo_headless")


def test_calibrate_reports_each_horizon_as_it_goes(monkeypatch, capsys):
    """A first compile takes minutes per horizon: the command must not sit silent until the
    whole table is done."""
    from rthcp_core.headless import trainer
    timed = []

    def fake_measure(planner, horizons, n, period_s):
        timed.extend(horizons)
        return [{"horizon": h, "mean_ms": 9.0, "std_ms": 1.0, "p50_ms": 9.0, "p99_ms": 11.0,
                 "max_ms": 12.0, "delay": 0.45, "delay_p99": 0.55, "he_min": 1,
                 "he_min_mean": 1, "update_included": False, "n": n} for h in horizons]

    monkeypatch.setattr(calibrate, "measure_inference_time", fake_measure)
    monkeypatch.setattr(trainer, "build_agent", lambda config: type("A", (), {"planner": None}))
    assert cli.main(["calibrate", "--horizons", "1", "5", "--n", "4"]) == 0
    out, err = capsys.readouterr()
    assert timed == [1, 5]
    assert err.count("compiling the planner") == 2 and "H^p = 5: T_i p99 11.0 ms" in err
    assert out.count("\n") >= 3                       # the table: header and one row each


def test_calibrate_refuses_the_td3_baseline(tmp_path, capsys):
    config = tmp_path / "td3.yaml"
    config.write_text("algorithm: td3\n")
    assert cli.main(["calibrate", "--config", str(config), "--n", "2"]) == 2
    assert "RunConfig.algorithm = 'td3': calibrate times the RT-HCP planner" \
        in capsys.readouterr().err


def test_counts_below_one_are_refused_by_the_parser(capsys):
    import pytest
    for argv in (["evaluate", "x.pt", "--episodes", "0"], ["bench", "plan", "--n", "-3"],
                 ["calibrate", "--horizons", "5", "0"]):
        with pytest.raises(SystemExit):
            cli.main(argv)
        assert "must be at least 1" in capsys.readouterr().err


def test_an_unusable_checkpoint_is_one_line_and_status_2_not_a_traceback(tmp_path, capsys):
    """`rthcp evaluate missing.pt` ended in a CheckpointError traceback, status 1."""
    assert cli.main(["evaluate", str(tmp_path / "missing.pt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rthcp: unusable checkpoint: ") and "no such checkpoint file" in err
    assert "Traceback" not in err and err.count("\n") == 1
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert cli.main(["evaluate", str(tmp_path / "junk.pt")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
