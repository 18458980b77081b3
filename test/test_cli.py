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
