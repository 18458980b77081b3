"""Evaluations beside the training: the same rows and the same training as in line; a
worker that fails is reported with its reason; a resumed run still repeats the whole one;
an evaluation shared between the worker and this process plays the same episodes."""
import csv
import dataclasses
import shutil

import pytest
import torch
from test_trainer import TINY_RTHCP

from rthcp_core.agent.methods import snapshot_networks
from rthcp_core.agent.schedule import Learner
from rthcp_core.config import RunConfig, ScheduleConfig
from rthcp_core.headless.evaluation import (BackgroundEvaluations, EvaluationFailed, EvaluationJob,
                                            Evaluator, InlineEvaluations, evaluate_beside,
                                            make_evaluations, worker_share)
from rthcp_core.headless.trainer import train
from rthcp_core.storage.checkpoint import latest_checkpoint, load_checkpoint


def _with(config: RunConfig, **schedule) -> RunConfig:
    return dataclasses.replace(config, schedule=dataclasses.replace(config.schedule,
                                                                     **schedule))


def _rows(out):
    return [(r["step"], r["episodes"], r["eval_return_mean"], r["gaps"])
            for r in csv.DictReader((out / "eval.csv").open())]


def _weights(out):
    payload = load_checkpoint(latest_checkpoint(out / "checkpoints"))
    return {f"{part}.{name}": tensor for part in ("agent", "model")
            for name, tensor in payload[part].items() if isinstance(tensor, torch.Tensor)}


def test_background_and_inline_evaluations_write_the_same_rows_and_train_the_same(tmp_path):
    """An evaluation draws only from streams of its own, so where it runs changes
    nothing: not its rows, not the weights the training ends with."""
    inline, background = tmp_path / "inline", tmp_path / "background"
    train(_with(TINY_RTHCP, background_eval=False), inline, progress=False)
    summary = train(_with(TINY_RTHCP, background_eval=True), background, progress=False)
    assert _rows(background) == _rows(inline) and len(_rows(inline)) == 4
    assert summary["evaluation_worker_cpu_s"] > 0
    a, b = _weights(inline), _weights(background)
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_a_resumed_run_with_background_evaluations_repeats_the_uninterrupted_run(tmp_path):
    """Killed after its first checkpoint: the checkpoint waited for the rows before it,
    and the evaluation at its own step is redone at the resume with the same weights."""
    config = _with(TINY_RTHCP, background_eval=True)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    train(config, whole, progress=False)
    shutil.copytree(whole, killed)
    checkpoints = sorted((killed / "checkpoints").glob("*.pt"))
    checkpoints[-1].unlink()
    first = int(checkpoints[0].stem.split("_")[1])
    # as if killed right after the first checkpoint: no row at or after its step yet
    rows = list(csv.DictReader((killed / "eval.csv").open()))
    with (killed / "eval.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(r for r in rows if int(r["step"]) < first)
    train(config, killed, progress=False)
    assert [row[:3] for row in _rows(killed)] == [row[:3] for row in _rows(whole)]
    a, b = _weights(whole), _weights(killed)
    for name in a:
        assert torch.equal(a[name], b[name]), name


def _job(weights: bytes, step: int = 0) -> EvaluationJob:
    return EvaluationJob(step=step, episodes_trained=0, wall_s=0.0, train_return=0.0,
                         episodes=1, seed=7, weights=weights)


def _played(results):
    """What an episode was: its return, its counts and every state and action."""
    return [(r.episode_return, r.gaps, r.late_plans, r.states.tobytes(), r.actions.tobytes())
            for r in results]


def test_an_evaluation_episode_is_a_function_of_its_weights_and_seed_alone():
    learner = Learner(TINY_RTHCP)
    weights = snapshot_networks(learner.model, learner.agent)
    evaluator = Evaluator(TINY_RTHCP, delay_steps=1)
    first = _played(evaluator.run(weights, range(3), seed=5))
    assert _played(evaluator.run(weights, range(3), seed=5)) == first
    assert _played(evaluator.run(weights, range(3), seed=6)) != first
    # not what was played before it: episode 2 alone, or after a different episode
    assert _played(evaluator.run(weights, range(2, 3), seed=5)) == first[2:]
    assert _played(Evaluator(TINY_RTHCP, delay_steps=1).run(weights, range(1, 3), seed=5)) \
        == first[1:]


def test_an_evaluation_shared_with_the_worker_plays_the_same_episodes_in_order():
    learner = Learner(TINY_RTHCP)
    weights = snapshot_networks(learner.model, learner.agent)
    here = Evaluator(TINY_RTHCP, delay_steps=1)
    asked = []

    def play_here(episodes):
        asked.append(episodes)
        return here.run(weights, episodes, seed=5)
    shared = evaluate_beside(BackgroundEvaluations(TINY_RTHCP, 1, []), weights, seed=5,
                             episodes=5, play_here=play_here)
    assert asked == [range(worker_share(5).stop, 5)] and worker_share(5) == range(2)
    assert _played(shared) == _played(Evaluator(TINY_RTHCP, delay_steps=1)
                                      .run(weights, range(5), seed=5))


def test_a_failing_worker_is_reported_with_its_reason():
    evaluations = BackgroundEvaluations(TINY_RTHCP, delay_steps=1, plan_times_s=[])
    try:
        evaluations.submit(_job(b"not a snapshot"))
        with pytest.raises(EvaluationFailed, match="evaluation failed in the worker"):
            evaluations.finished(wait_before_step=1)
    finally:
        evaluations.close()


def test_the_worker_answers_in_order_and_only_waits_where_asked():
    learner = Learner(TINY_RTHCP)
    weights = snapshot_networks(learner.model, learner.agent)
    evaluations = BackgroundEvaluations(TINY_RTHCP, delay_steps=1, plan_times_s=[])
    try:
        for step in (0, 100, 200):
            evaluations.submit(_job(weights, step))
        done = evaluations.finished(wait_before_step=200)     # 0 and 100 at least
        assert [job.step for job, _ in done][:2] == [0, 100]
        done += evaluations.finished(wait_before_step=201)
        assert [job.step for job, _ in done] == [0, 100, 200] and evaluations.pending() == 0
        inline = _played(Evaluator(TINY_RTHCP, delay_steps=1).run(weights, range(1), seed=7))
        assert all(_played(results) == inline for _, results in done)
    finally:
        evaluations.close()


def test_the_worker_plays_its_share_while_this_process_plays_its_own():
    """Its share is handed out before this process plays, even to a worker still
    starting up (it was not: the worker sat idle until this process had played)."""
    learner = Learner(TINY_RTHCP)
    weights = snapshot_networks(learner.model, learner.agent)
    evaluations = BackgroundEvaluations(TINY_RTHCP, delay_steps=1, plan_times_s=[])
    handed_out = []

    def play_here(episodes):
        handed_out.append(evaluations._sent == evaluations.pending() == 1)
        return Evaluator(TINY_RTHCP, delay_steps=1).run(weights, episodes, seed=7)
    try:
        evaluations.submit(dataclasses.replace(_job(weights), episodes=2), play_here)
        assert handed_out == [True]
        [(_, results)] = evaluations.finished(wait_before_step=1)
        assert _played(results) == _played(Evaluator(TINY_RTHCP, delay_steps=1)
                                           .run(weights, range(2), seed=7))
    finally:
        evaluations.close()


def test_a_run_that_stops_at_a_return_evaluates_in_line():
    assert isinstance(make_evaluations(_with(TINY_RTHCP, stop_return=100.0), 1, []),
                      InlineEvaluations)
    assert ScheduleConfig().background_eval is True
