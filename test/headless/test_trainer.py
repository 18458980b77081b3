"""Training smoke runs on the twin: RT-HCP beats a random policy; outputs, resume, CLI."""
import csv
import dataclasses
import json

import numpy as np
import pytest

from rthcp_core.agent.planner import HybridPlanner
from rthcp_core.config import (ConfigError, ModelConfig, PlannerConfig, RunConfig, ScheduleConfig,
                               TaskConfig, TD3Config)
from rthcp_core.headless import cli
from rthcp_core.headless.trainer import evaluate, train
from rthcp_core.system.twin import make_env

SMOKE = RunConfig(
    seed=0, delay_steps=1,
    planner=PlannerConfig(population=120, policy_samples=20, elites=12, torch_compile=False),
    td3=TD3Config(hidden_sizes=[64, 64], batch_size=128),
    model=ModelConfig(max_fit_steps=200),
    schedule=ScheduleConfig(total_steps=1500, learning_starts=500, model_fit_first=500,
                            model_fit_every=500, imagination_every=500,
                            imagination_rollouts=128, imagination_updates=100,
                            eval_every=1500, eval_episodes=2, final_eval_episodes=2,
                            checkpoint_every=1000))


def _random_policy_return(config: RunConfig, episodes: int = 3) -> float:
    env = make_env(config)
    rng = np.random.default_rng(0)
    returns = []
    for episode in range(episodes):
        env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            _, reward, term, trunc, _ = env.step(rng.uniform(-1, 1, size=1).astype(np.float32))
            total += reward
            done = term or trunc
        returns.append(total)
    return float(np.mean(returns))


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    summary = train(SMOKE, out, progress=False)
    return out, summary


def test_smoke_run_beats_a_random_policy(smoke_run):
    _, summary = smoke_run
    assert summary["final_eval_return"] > 1.3 * _random_policy_return(SMOKE)


def test_smoke_run_leaves_curve_csv_checkpoints_and_summary(smoke_run):
    out, summary = smoke_run
    rows = list(csv.DictReader((out / "eval.csv").open()))
    assert [int(r["step"]) for r in rows][0] == 0 and len(rows) >= 2
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert sorted(p.name for p in (out / "checkpoints").glob("*.pt"))
    assert json.loads((out / "summary.json").read_text())["steps"] == summary["steps"]
    assert summary["learner"]["model_fits"] >= 1 and summary["learner"]["td3_updates"] > 0
    assert all(int(r["gaps"]) == 0 for r in rows)


def test_resume_continues_from_the_last_checkpoint(smoke_run, tmp_path):
    out, summary = smoke_run
    longer = dataclasses.replace(SMOKE, schedule=dataclasses.replace(SMOKE.schedule,
                                                                     total_steps=2000))
    resumed = train(longer, out, progress=False)
    assert resumed["steps"] >= 2000
    assert resumed["episodes"] > summary["episodes"]


def test_evaluate_reports_table_two_figures(smoke_run, tmp_path):
    out, _ = smoke_run
    checkpoint = sorted((out / "checkpoints").glob("*.pt"))[-1]
    report = evaluate(checkpoint, 2, tmp_path)
    assert set(report) >= {"return", "swing_up_time_s", "rotor_deviation_max_rad", "gaps"}
    assert (tmp_path / "trajectory.png").exists()
    # strict JSON (no Infinity / NaN), even where the smoke policy never swings up
    json.loads((tmp_path / "evaluation.json").read_text(),
               parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    json.loads((out / "summary.json").read_text(),
               parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))


def test_evaluate_with_a_worker_reports_what_it_reports_without(smoke_run, tmp_path):
    """Half of the episodes in a second process: the same episodes, so the same report."""
    out, _ = smoke_run
    checkpoint = sorted((out / "checkpoints").glob("*.pt"))[-1]
    evaluate(checkpoint, 3, tmp_path / "worker", worker=True)
    evaluate(checkpoint, 3, tmp_path / "alone", worker=False)
    reports = [json.loads((tmp_path / name / "evaluation.json").read_text())
               for name in ("worker", "alone")]
    assert reports[0] == reports[1] and len(reports[0]["per_episode"]) == 3


def test_evaluate_runs_the_policy_under_another_d_where_asked(smoke_run, tmp_path, capsys):
    out, _ = smoke_run
    checkpoint = sorted((out / "checkpoints").glob("*.pt"))[-1]
    trained = evaluate(checkpoint, 1, tmp_path / "own")["delay_steps"]
    assert cli.main(["evaluate", str(checkpoint), "--episodes", "1",
                     "--delay", str(trained + 1)]) == 0
    report = json.loads((out / f"evaluation_d{trained + 1}" / "evaluation.json").read_text())
    assert report["delay_steps"] == trained + 1 and report["trained_delay_steps"] == trained
    with pytest.raises(ConfigError, match="delay_steps = 0"):
        evaluate(checkpoint, 1, tmp_path / "bad", delay_steps=0)
    with pytest.raises(SystemExit):
        cli.main(["evaluate", str(checkpoint), "--delay", "0"])
    assert "must be at least 1" in capsys.readouterr().err


def test_cli_refuses_an_invalid_config_naming_it(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("planner:\n  elites: 900\n")
    assert cli.main(["train", "--config", str(bad), "--output", str(tmp_path / "o")]) == 2
    assert "PlannerConfig.elites = 900" in capsys.readouterr().err


def test_cli_refuses_a_corrupt_checkpoint(tmp_path, capsys):
    bad = tmp_path / "checkpoint_00000001.pt"
    bad.write_bytes(b"not a checkpoint")
    assert cli.main(["evaluate", str(bad), "--output", str(tmp_path)]) == 2   # no traceback
    assert "unusable checkpoint" in capsys.readouterr().err


# A TD3 run of a few hundred 50-step ticks: seconds, for the resume bookkeeping tests.
# Evaluations in line: a worker process costs seconds to start (test_evaluation.py runs
# these configs with one too).
TINY = RunConfig(
    algorithm="td3", seed=0, delay_steps=1, task=TaskConfig(episode_steps=50),
    td3=TD3Config(hidden_sizes=[16, 16], batch_size=32),
    schedule=ScheduleConfig(total_steps=300, learning_starts=64, eval_every=100,
                            eval_episodes=1, final_eval_episodes=2, checkpoint_every=200,
                            background_eval=False))


def _eval_steps(out):
    return [int(r["step"]) for r in csv.DictReader((out / "eval.csv").open())]


def test_resume_drops_evaluations_newer_than_the_checkpoint(tmp_path):
    """A run killed after an evaluation but before the next checkpoint: the resumed run
    retrains from the checkpoint, so the rows after it describe a lost trajectory."""
    train(TINY, tmp_path, progress=False)
    checkpoints = sorted((tmp_path / "checkpoints").glob("*.pt"))
    assert len(checkpoints) == 2
    checkpoints[-1].unlink()                      # the kill: only the first one survives
    resumed_from = int(checkpoints[0].stem.split("_")[1])
    summary = train(TINY, tmp_path, progress=False)
    steps = _eval_steps(tmp_path)
    assert steps == sorted(set(steps))            # one row per step, in order
    assert steps[-1] == summary["steps"]          # the final evaluation is of this run
    assert [s for s in steps if s <= resumed_from] == [0, 100, resumed_from]


def test_resumed_exploration_noise_continues_its_decay(tmp_path, monkeypatch):
    """The exploration schedule reads the training step; after a resume it started at 0."""
    from rthcp_core.agent.td3 import TD3Agent
    first = train(TINY, tmp_path, progress=False)
    seen = []
    original = TD3Agent.exploration_std
    monkeypatch.setattr(TD3Agent, "exploration_std",
                        lambda self, step: seen.append(step) or original(self, step))
    longer = dataclasses.replace(TINY, schedule=dataclasses.replace(TINY.schedule,
                                                                    total_steps=400))
    train(longer, tmp_path, progress=False)
    assert seen and seen[0] == first["steps"] and seen == sorted(seen)


def test_a_fresh_run_sets_the_run_it_replaces_aside(tmp_path):
    """resume=False (--fresh, the demo) overwrites eval.csv and summary.json; an older, longer
    run's checkpoints stayed, and were what the demo evaluated and the next resume loaded.
    They move to previous/, one deep, so a mistaken --fresh loses nothing."""
    from rthcp_core.storage.checkpoint import latest_checkpoint, load_checkpoint
    first = train(TINY, tmp_path, progress=False)
    shorter = dataclasses.replace(TINY, schedule=dataclasses.replace(TINY.schedule,
                                                                     total_steps=150))
    summary = train(shorter, tmp_path, progress=False, resume=False)
    latest = latest_checkpoint(tmp_path / "checkpoints")
    assert load_checkpoint(latest)["meta"]["step"] == summary["steps"] < 300
    assert len(list((tmp_path / "checkpoints").glob("*.pt"))) == 1
    previous = tmp_path / "previous"
    assert json.loads((previous / "summary.json").read_text())["steps"] == first["steps"]
    assert len(list((previous / "checkpoints").glob("*.pt"))) == 2
    train(shorter, tmp_path, progress=False, resume=False)      # one deep: the first run goes
    assert json.loads((previous / "summary.json").read_text())["steps"] == summary["steps"]


def test_a_calibrated_run_resumes_and_is_evaluated_with_the_d_it_trained_with(tmp_path,
                                                                            monkeypatch):
    """delay_steps = 0 calibrates d once; a resume or an evaluation measuring again could
    pick another d on a busier machine and judge the policy under a delay it never had."""
    from rthcp_core.headless import trainer
    from rthcp_core.storage.checkpoint import latest_checkpoint, load_checkpoint
    calibrating = dataclasses.replace(TINY, delay_steps=0)
    monkeypatch.setattr(trainer, "calibrated_delay", lambda *args, **kwargs: (1, []))
    train(calibrating, tmp_path, progress=False)
    latest = latest_checkpoint(tmp_path / "checkpoints")
    assert load_checkpoint(latest)["meta"]["delay_steps"] == 1

    def must_not_calibrate(*args, **kwargs):
        raise AssertionError("calibrated again")
    monkeypatch.setattr(trainer, "calibrated_delay", must_not_calibrate)
    longer = dataclasses.replace(calibrating, schedule=dataclasses.replace(
        calibrating.schedule, total_steps=400))
    assert train(longer, tmp_path, progress=False)["delay_steps"] == 1
    report = trainer.evaluate(latest_checkpoint(tmp_path / "checkpoints"), 1, tmp_path / "ev")
    assert report["delay_steps"] == 1
    assert 0.0 <= report["upright_fraction"]["mean"] <= 1.0


def test_the_planner_is_warmed_up_for_the_calibrated_d(monkeypatch):
    """The compiled planner compiles once per d: warmed up only for the d = 1 it measured
    with, a calibrated d = 2 compiled again in the first training episode."""
    from rthcp_core.headless import trainer
    warmed = []
    original = HybridPlanner.warmup
    monkeypatch.setattr(HybridPlanner, "warmup",
                        lambda self, d: warmed.append(d) or original(self, d))
    monkeypatch.setattr(trainer, "calibrated_delay", lambda *args, **kwargs: (2, []))
    config = RunConfig(delay_steps=0, td3=TD3Config(hidden_sizes=[16, 16]),
                       planner=PlannerConfig(population=20, policy_samples=4, elites=4,
                                             torch_compile=False))
    agent = trainer.build_agent(config)
    assert agent.delay_steps == 2 and warmed == [1, 2]


def test_a_resumed_run_reports_the_wall_and_cpu_time_of_the_whole_run(tmp_path):
    """summary.json's wall_s is how the 20-minute target is judged: after a resume it
    counted only the resumed part."""
    from rthcp_core.storage.checkpoint import latest_checkpoint, load_checkpoint
    first = train(TINY, tmp_path, progress=False)
    saved = load_checkpoint(latest_checkpoint(tmp_path / "checkpoints"))["meta"]
    assert 0 < saved["wall_s"] <= first["wall_s"] + 0.1 and saved["cpu_s"] > 0
    longer = dataclasses.replace(TINY, schedule=dataclasses.replace(TINY.schedule,
                                                                    total_steps=400))
    resumed = train(longer, tmp_path, progress=False)
    assert resumed["wall_s"] >= saved["wall_s"] and resumed["cpu_s"] >= saved["cpu_s"]
    rows = list(csv.DictReader((tmp_path / "eval.csv").open()))
    assert [float(r["wall_s"]) for r in rows] == sorted(float(r["wall_s"]) for r in rows)


TINY_RTHCP = dataclasses.replace(
    TINY, algorithm="rthcp",
    planner=PlannerConfig(population=24, policy_samples=4, elites=4, horizon=3,
                          torch_compile=False),
    model=ModelConfig(max_fit_steps=20),
    schedule=dataclasses.replace(TINY.schedule, model_fit_first=64, model_fit_every=100,
                                 imagination_every=100, imagination_rollouts=16,
                                 imagination_horizon=3, imagination_updates=10))


@pytest.mark.parametrize("config", [TINY, TINY_RTHCP], ids=["td3", "rthcp"])
def test_a_resumed_run_repeats_the_uninterrupted_run_bit_for_bit(config, tmp_path):
    """A run killed after its first checkpoint and resumed ends where the uninterrupted run
    ends: the same evaluations and the same weights. It did not while the exploration
    draws, the planner's sampling and D_im restarted at the resume."""
    import shutil

    from rthcp_core.storage.checkpoint import latest_checkpoint, load_checkpoint
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    train(config, whole, progress=False)
    shutil.copytree(whole, killed)
    checkpoints = sorted((killed / "checkpoints").glob("*.pt"))
    assert len(checkpoints) == 2
    checkpoints[-1].unlink()
    train(config, killed, progress=False)

    def evaluations(out):
        return [(r["step"], r["eval_return_mean"]) for r in csv.DictReader((out / "eval.csv").open())]
    assert evaluations(killed) == evaluations(whole)
    a = load_checkpoint(latest_checkpoint(whole / "checkpoints"))
    b = load_checkpoint(latest_checkpoint(killed / "checkpoints"))
    assert a["meta"]["step"] == b["meta"]["step"]
    for part in ("agent", "model"):
        for name, tensor in a[part].items():
            if hasattr(tensor, "shape"):
                assert (tensor == b[part][name]).all(), f"{part}.{name} differs"
    for name in ("state", "action", "next_state"):
        np.testing.assert_array_equal(a["imagined"][name], b["imagined"][name])


def test_evaluations_stay_at_multiples_of_eval_every_and_the_last_is_the_final_policy(
        tmp_path):
    """Episodes end where they end (here often early, at a tight rotor limit): each
    evaluation is at the first episode boundary past its multiple of eval_every, not
    eval_every after the previous one, and the run's last row evaluates its final policy."""
    config = dataclasses.replace(
        TINY, task=dataclasses.replace(TINY.task, rotor_limit_cos=0.995),
        schedule=dataclasses.replace(TINY.schedule, total_steps=330, eval_every=60))
    summary = train(config, tmp_path, progress=False)
    steps = _eval_steps(tmp_path)
    periodic = steps[:-1] if steps[-1] % 60 else steps
    assert [s // 60 for s in periodic] == list(range(len(periodic)))
    assert all(s - 60 * k < config.task.episode_steps for k, s in enumerate(periodic))
    assert steps[-1] == summary["steps"] >= 330
    assert any(s % 60 for s in steps[1:])         # boundaries did fall off the multiples


def test_resuming_into_another_experiment_is_refused(tmp_path):
    from rthcp_core.config import ConfigError
    train(TINY, tmp_path, progress=False)
    other = dataclasses.replace(TINY, seed=7,
                                td3=dataclasses.replace(TINY.td3, tau=TINY.td3.tau / 2))
    with pytest.raises(ConfigError, match=r"another run: seed = 0 there, 7 here; td3.tau"):
        train(other, tmp_path, progress=False)
    assert cli.main(["train", "--algorithm", "rthcp", "--steps", "400", "--delay", "1",
                     "--output", str(tmp_path), "--quiet"]) == 2
    # going on for longer, reporting more often: the same experiment
    longer = dataclasses.replace(TINY, schedule=dataclasses.replace(
        TINY.schedule, total_steps=400, eval_every=50, checkpoint_every=100))
    assert train(longer, tmp_path, progress=False)["steps"] >= 400


def test_the_final_row_evaluates_final_eval_episodes_the_others_eval_episodes(tmp_path,
                                                                             monkeypatch):
    from rthcp_core.headless.evaluation import Evaluator
    asked = []
    original = Evaluator.run
    monkeypatch.setattr(Evaluator, "run", lambda self, weights, episodes, seed:
                        asked.append(episodes) or original(self, weights, episodes, seed))
    config = dataclasses.replace(TINY, schedule=dataclasses.replace(
        TINY.schedule, total_steps=150, final_eval_episodes=3))
    train(config, tmp_path, progress=False)
    assert asked == [range(1)] * (len(_eval_steps(tmp_path)) - 1) + [range(3)] \
        and len(asked) >= 3


@pytest.mark.parametrize("config", [TINY, TINY_RTHCP], ids=["td3", "rthcp"])
def test_build_agent_wires_make_controller_and_times_with_decision_times(config,
                                                                         monkeypatch):
    """The trainer's controller and T_i come from the code the planner node uses:
    controllers.make_controller (seeds, branch) and calibrate.decision_times."""
    from rthcp_core.agent.controllers import make_controller
    from rthcp_core.headless import calibrate, trainer
    timed = []
    monkeypatch.setattr(trainer, "decision_times", lambda controller, **kwargs:
                        timed.append(kwargs) or calibrate.decision_times(controller, **kwargs))
    jittered = dataclasses.replace(config, seed=3, inference_jitter=True)
    agent = trainer.build_agent(jittered)
    assert timed == [{"n": 100, "pending_steps": 1, "warmup": 10, "seed": 3}]
    assert len(agent.plan_times_s) == 100 and agent.delay_steps == 1
    reference = make_controller(jittered, agent.learner.model, agent.learner.agent, lambda: 0)
    assert type(agent.controller) is type(reference)
    # timing explores nothing: the exploration stream is still where make_controller seeded it
    assert agent.controller.rng.bit_generator.state == reference.rng.bit_generator.state
    assert (agent.planner is None) == (config.algorithm == "td3")
    if agent.planner is not None:
        assert agent.planner is agent.controller.planner
        assert agent.planner.seed == reference.planner.seed
    agent.step_ref["step"] = 10_000
    assert agent.controller.noise_std() == pytest.approx(
        agent.learner.agent.exploration_std(10_000))
