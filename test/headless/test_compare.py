"""`rthcp compare`: runs grouped by what their configs differ in, never-reached seeds kept,
stale evaluations flagged, unreadable run directories refused by name."""
import csv
import dataclasses
import json
import math

import pytest
import yaml

from rthcp_core.config import RunConfig, ScheduleConfig, TaskConfig, TD3Config, to_dict
from rthcp_core.headless import cli, compare
from rthcp_core.headless.trainer import train
from rthcp_core.validation import InvalidInput


def _fake_run(path, returns, seed=0, algorithm="rthcp", delay_steps=2, checkpoints=(20000,),
              evaluated=None, every=2500):
    """A run directory as `rthcp train` leaves it, with the evaluation returns given."""
    path.mkdir(parents=True)
    config = dataclasses.replace(RunConfig(), seed=seed, algorithm=algorithm,
                                 delay_steps=delay_steps)
    (path / "config.yaml").write_text(yaml.safe_dump(to_dict(config)))
    (path / "summary.json").write_text(json.dumps({"steps": every * (len(returns) - 1),
                                                   "wall_s": 60.0,
                                                   "delay_steps": delay_steps}))
    with (path / "eval.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["step", "eval_return_mean", "eval_return_std"])
        for i, value in enumerate(returns):
            writer.writerow([i * every, value, 1.0])
    (path / "checkpoints").mkdir()
    for step in checkpoints:
        (path / "checkpoints" / f"checkpoint_{step:08d}.pt").write_bytes(b"")
    if evaluated is not None:
        (path / "evaluation").mkdir()
        (path / "evaluation" / "evaluation.json").write_text(json.dumps({
            "checkpoint": str(path / "checkpoints" / f"checkpoint_{evaluated:08d}.pt"),
            "return": {"mean": 450.0, "std": 1.0}, "swing_up_time_s": {"mean": 1.2, "std": 0.0},
            "rotor_deviation_mean_rad": {"mean": 0.3, "std": 0.0},
            "rotor_deviation_max_rad": {"mean": 1.0, "std": 0.0},
            "upright_fraction": {"mean": 0.9, "std": 0.0}, "per_episode": [{}]}))
    return path


def test_groups_span_seeds_and_a_seed_that_never_got_there_counts_as_never(tmp_path):
    runs = [compare.load_run(_fake_run(tmp_path / "r0", [100, 320, 400], seed=0)),
            compare.load_run(_fake_run(tmp_path / "r1", [100, 200, 250], seed=1)),
            compare.load_run(_fake_run(tmp_path / "r2", [100, 200, 310], seed=2)),
            compare.load_run(_fake_run(tmp_path / "t0", [50, 310, 90], seed=0,
                                       algorithm="td3", delay_steps=1)),
            compare.load_run(_fake_run(tmp_path / "t1", [50, 60, 90], seed=1,
                                       algorithm="td3", delay_steps=1)),
            compare.load_run(_fake_run(tmp_path / "t2", [50, 60, 70], seed=2,
                                       algorithm="td3", delay_steps=1))]
    result = compare.compare(runs)
    assert result["variant_fields"] == ["algorithm", "delay_steps"]
    rthcp, td3 = result["groups"]
    assert rthcp["group"] == "algorithm=rthcp delay_steps=2"
    assert rthcp["seeds"] == [0, 1, 2]
    assert rthcp["steps_to_threshold"] == [2500, None, 5000]
    # the median of (2500, never, 5000) is 5000: dropping the failure would give 3750
    assert rthcp["median_steps_to_threshold"] == 5000
    assert td3["steps_to_threshold"] == [2500, None, None]
    assert td3["median_steps_to_threshold"] == math.inf
    assert td3["best_eval_return"] == [310.0, 90.0, 70.0]
    assert td3["final_eval_return"] == [90.0, 90.0, 70.0]
    assert rthcp["delay_steps"] == [2, 2, 2] and td3["delay_steps"] == [1, 1, 1]
    assert compare.compare(runs, threshold=200.0)["groups"][0]["steps_to_threshold"] == \
        [2500, 2500, 2500]
    table = compare.format_table(result)
    assert "median steps to return 300: 5000" in table
    assert "median steps to return 300: never" in table


def test_an_evaluation_of_an_older_checkpoint_is_flagged_stale(tmp_path):
    current = compare.load_run(_fake_run(tmp_path / "a", [100, 400], seed=0,
                                         checkpoints=(20000,), evaluated=20000))
    resumed = compare.load_run(_fake_run(tmp_path / "b", [100, 400], seed=1,
                                         checkpoints=(20000, 40000), evaluated=20000))
    assert current.evaluation_is_current and not resumed.evaluation_is_current
    (group,) = compare.compare([current, resumed])["groups"]
    assert group["evaluation_is_current"] == [True, False]
    assert group["policy_rotor_deviation_mean_rad"] == [0.3, 0.3]
    assert group["median_policy_swing_up_time_s"] == 1.2
    table = compare.format_table(compare.compare([current, resumed]))
    assert table.count("STALE") == 1


def test_an_evaluation_under_another_d_is_flagged_stale(tmp_path):
    """`rthcp evaluate --delay D` judges a policy under a d it did not train with; written
    where `compare` reads a run's own evaluation, it must not pass for one."""
    paths = [_fake_run(tmp_path / name, [100, 400], seed=seed, evaluated=20000)
             for seed, name in enumerate("ab")]
    for path, ran in zip(paths, (2, 1)):
        report = json.loads((path / "evaluation" / "evaluation.json").read_text())
        report.update(delay_steps=ran, trained_delay_steps=2)
        (path / "evaluation" / "evaluation.json").write_text(json.dumps(report))
    own, other = (compare.load_run(path) for path in paths)
    assert own.evaluation_is_current and not other.evaluation_is_current
    table = compare.format_table(compare.compare([own, other]))
    assert table.count("STALE") == 1 and "evaluated at d = 1, trained at d = 2" in table


def test_a_policy_that_did_not_always_swing_up_is_shown_so_not_as_unevaluated(tmp_path):
    path = _fake_run(tmp_path / "a", [100, 400], evaluated=20000)
    report = json.loads((path / "evaluation" / "evaluation.json").read_text())
    report["swing_up_time_s"] = {"mean": None, "std": None, "finite_fraction": 0.7}
    (path / "evaluation" / "evaluation.json").write_text(json.dumps(report))
    result = compare.compare([compare.load_run(path)])
    assert result["groups"][0]["policy_swing_up_time_s"] == [math.inf]
    table = compare.format_table(result)
    assert f"swing-up {compare.PARTIAL} s" in table
    assert "never swung up" in table


def test_a_run_given_twice_is_refused(tmp_path):
    run = compare.load_run(_fake_run(tmp_path / "a", [100, 400]))
    with pytest.raises(InvalidInput, match="given more than once"):
        compare.compare([run, compare.load_run(tmp_path / "a" / ".." / "a")])


def test_evaluate_missing_evaluates_only_missing_and_stale_runs(tmp_path, monkeypatch):
    calls = []

    def fake_evaluate(checkpoint, episodes, out):
        calls.append((checkpoint.name, episodes))
        out.mkdir(exist_ok=True)
        (out / "evaluation.json").write_text(json.dumps({"checkpoint": str(checkpoint)}))

    monkeypatch.setattr("rthcp_core.headless.trainer.evaluate", fake_evaluate)
    runs = [compare.load_run(_fake_run(tmp_path / "done", [1, 2], seed=0, evaluated=20000)),
            compare.load_run(_fake_run(tmp_path / "stale", [1, 2], seed=1,
                                       checkpoints=(20000, 40000), evaluated=20000)),
            compare.load_run(_fake_run(tmp_path / "none", [1, 2], seed=2))]
    evaluated = compare.evaluate_missing(runs, episodes=4)
    assert calls == [("checkpoint_00040000.pt", 4), ("checkpoint_00020000.pt", 4)]
    assert all(run.evaluation_is_current for run in evaluated)


def test_what_is_not_a_finished_run_is_refused_naming_the_file(tmp_path):
    with pytest.raises(InvalidInput, match="not a directory"):
        compare.load_run(tmp_path / "nowhere")
    run = _fake_run(tmp_path / "run", [100, 200])
    (run / "summary.json").unlink()
    with pytest.raises(InvalidInput, match="lacks summary.json"):
        compare.load_run(run)
    run = _fake_run(tmp_path / "bad_csv", [100, 200])
    (run / "eval.csv").write_text("step,eval_return_mean,eval_return_std\n0,100,1\n2500,oops,1\n")
    with pytest.raises(InvalidInput, match="eval.csv line 3"):
        compare.load_run(run)
    (run / "eval.csv").write_text("when,score\n0,100\n")
    with pytest.raises(InvalidInput, match=r"no step or eval_return_mean column \(columns "
                                           r"\['when', 'score'\]\)"):
        compare.load_run(run)
    run = _fake_run(tmp_path / "bad_json", [100, 200])
    (run / "summary.json").write_text("{truncated")
    with pytest.raises(InvalidInput, match="summary.json: not valid JSON"):
        compare.load_run(run)
    with pytest.raises(InvalidInput, match="no runs"):
        compare.compare([])


# two seconds-long TD3 runs: the CLI end to end on what `rthcp train` really writes
TINY = RunConfig(
    algorithm="td3", seed=0, delay_steps=1, task=TaskConfig(episode_steps=50),
    td3=TD3Config(hidden_sizes=[16, 16], batch_size=32),
    schedule=ScheduleConfig(total_steps=200, learning_starts=64, eval_every=100,
                            eval_episodes=1, final_eval_episodes=1, checkpoint_every=200))


def test_cli_compares_real_runs_and_evaluates_them(tmp_path, capsys):
    for seed in (0, 1):
        train(dataclasses.replace(TINY, seed=seed), tmp_path / f"s{seed}", progress=False)
    out = tmp_path / "cmp"
    assert cli.main(["compare", str(tmp_path / "s0"), str(tmp_path / "s1"), "--evaluate", "1",
                     "--threshold", "-1", "--output", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "algorithm=td3 delay_steps=1: 2 run(s), median steps to return -1: 0" in printed
    report = json.loads((out / "compare.json").read_text())
    (group,) = report["groups"]
    assert group["seeds"] == [0, 1]
    assert group["evaluation_is_current"] == [True, True]
    assert all(value is not None for value in group["policy_return"])
    assert (out / "learning_curves.png").stat().st_size > 0
    assert (tmp_path / "s0" / "evaluation" / "evaluation.json").is_file()
    assert cli.main(["compare", str(tmp_path / "missing"), "--output", str(out)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_the_plot_draws_every_groups_success_return(tmp_path, monkeypatch):
    """Groups that differ in task.success_return each get their threshold line, not only
    the first group's."""
    from rthcp_core.headless import plots
    drawn = []
    monkeypatch.setattr(plots, "save_returns_plot",
                        lambda fig, ax, path, threshold, *args, **kwargs: drawn.append(threshold))
    runs = []
    for name, success in (("a", 300.0), ("b", 250.0)):
        path = _fake_run(tmp_path / name, [100, 320])
        config = yaml.safe_load((path / "config.yaml").read_text())
        config["task"]["success_return"] = success
        (path / "config.yaml").write_text(yaml.safe_dump(config))
        runs.append(compare.load_run(path))
    result = compare.compare(runs)
    assert [group["threshold"] for group in result["groups"]] == [[300.0], [250.0]]
    compare.plot(runs, result, tmp_path / "curves.png")
    assert sorted(drawn[0]) == [250.0, 300.0]
