"""The `rthcp` command line: flags reach what they configure."""
from rthcp_core import calibrate, cli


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

    from rthcp_core import demo
    seen = {}
    monkeypatch.setattr(demo, "run_demo",
                        lambda output, quick=False: seen.update(output=output) or 0)
    assert cli.main(["demo"]) == 0
    assert seen["output"] == Path("runs/demo_headless")
