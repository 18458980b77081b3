"""Headless training and evaluation on the twin: the main job behind `rthcp train/evaluate`.

One path for every algorithm: RT-HCP (hybrid model + CEM d-step MPC + TD3), the TD3
baseline, RT-PETS and RT-TDMPC run in the same delay-MDP runner, with the same twin, task
and evaluation, so their learning curves compare under identical conditions.
"""
from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import yaml

from rthcp_core.agent.controllers import make_controller
from rthcp_core.agent.methods import make_learner, snapshot_networks
from rthcp_core.agent.schedule import LearnerCore, config_differences
from rthcp_core.config import HORIZON_FIELDS, ConfigError, RunConfig, from_dict, to_dict
from rthcp_core.headless.calibrate import calibrated_delay, decision_times
from rthcp_core.headless.evaluation import (BackgroundEvaluations, EvaluationJob, evaluate_beside,
                                            make_evaluations, play_episodes)
from rthcp_core.headless.metrics import episode_metrics, report_json, summarise
from rthcp_core.headless.plots import learning_curve, trajectory
from rthcp_core.headless.runner import make_runner
from rthcp_core.storage.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from rthcp_core.system.task import episode_seed
from rthcp_core.system.twin import make_env
from rthcp_core.validation import InvalidInput

log = logging.getLogger(__name__)

EVAL_FIELDS = ["step", "episodes", "wall_s", "eval_return_mean", "eval_return_std",
               "eval_return_min", "eval_return_max", "train_return_last", "gaps",
               "late_plans", "delay_steps"]


@dataclass
class Agent:
    """What a run controls with: the learner's networks wrapped in a controller."""

    learner: LearnerCore
    controller: object
    planner: object | None            # the controller's planner (TD3: none)
    delay_steps: int
    plan_times_s: list
    step_ref: dict                 # the training step, read by the exploration schedule

    def random_state(self) -> dict:
        """The exploration draws and the planner's sampling, so a resume goes on with them."""
        return {"exploration": self.controller.rng.bit_generator.state,
                "planner": self.planner.generator.get_state() if self.planner else None}

    def set_random_state(self, state: dict) -> None:
        self.controller.rng.bit_generator.state = state["exploration"]
        if self.planner is not None and state.get("planner") is not None:
            self.planner.generator.set_state(state["planner"])


def build_agent(config: RunConfig, learner: LearnerCore | None = None) -> Agent:
    """Learner + controller; d from the config, or calibrated from measured T_i."""
    torch.set_num_threads(config.torch_threads)
    learner = learner or make_learner(config)
    step_ref = {"step": 0}
    controller = make_controller(config, learner.model, learner.agent,
                                 training_step=lambda: step_ref["step"])
    planner = controller.planner
    controller.warmup(max(config.delay_steps, 1))
    times: list = []
    pending_steps = max(config.delay_steps, 1)

    def measure_times() -> list:
        return decision_times(controller, n=100, pending_steps=pending_steps, warmup=10,
                              seed=config.seed)
    if config.inference_jitter and config.delay_steps > 0:
        times = measure_times()
    delay = config.delay_steps
    if delay == 0:
        def measure() -> dict:
            times[:] = measure_times()
            return {"p99_ms": float(np.percentile(times, 99)) * 1e3}
        # the same rule as the planner node: re-measured if one stall sets d past H^p
        # (TD3's "plan" is one action)
        delay, _ = calibrated_delay(measure, config.plan_horizon, config.task.period_s,
                                    horizon_name=HORIZON_FIELDS.get(config.algorithm,
                                                                    "the TD3 action"))
        if delay != pending_steps:
            controller.warmup(delay)   # compiled for this d now, not inside the first episode
    return Agent(learner, controller, planner, delay, times, step_ref)


def play_here(config: RunConfig, agent: Agent, seed: int) -> Callable[[range], list]:
    """Evaluation episodes ``seed + i`` played by the run's own controller; the streams
    the training draws from are put back afterwards, so a checkpoint written next holds
    what it would hold had a worker played them."""
    def play(episodes: range) -> list:
        saved = agent.random_state()
        try:
            return play_episodes(config, agent.controller, agent.delay_steps,
                                 agent.plan_times_s, make_env(config), seed, episodes)
        finally:
            agent.set_random_state(saved)
    return play


def evaluate_episodes(config: RunConfig, agent: Agent, episodes: int, seed: int,
                      worker: BackgroundEvaluations | None = None) -> list:
    """Episodes without exploration noise on a separately seeded twin; with a ``worker``
    (started, closed here), it plays the first half of them meanwhile: the same episodes."""
    if worker is None:
        return play_here(config, agent, seed)(range(episodes))
    weights = snapshot_networks(agent.learner.model, agent.learner.agent)
    return evaluate_beside(worker, weights, seed, episodes, play_here(config, agent, seed))


def _row(job: EvaluationJob, results, delay) -> dict:
    """An eval.csv row: the training's step, episodes and clock when the weights were
    taken (an evaluation beside the training finishes later), and the episodes' outcome."""
    returns = np.array([r.episode_return for r in results])
    return {"step": job.step, "episodes": job.episodes_trained, "wall_s": round(job.wall_s, 1),
            "eval_return_mean": float(returns.mean()), "eval_return_std": float(returns.std()),
            "eval_return_min": float(returns.min()), "eval_return_max": float(returns.max()),
            "train_return_last": job.train_return, "gaps": int(sum(r.gaps for r in results)),
            "late_plans": int(sum(r.late_plans for r in results)), "delay_steps": delay}


def train(config: RunConfig, output_dir: str | Path, progress: bool = True,
          resume: bool = True) -> dict:
    """Train on the twin; writes eval.csv, learning_curve.png, checkpoints and summary.json."""
    out = Path(output_dir)
    if not resume:
        _set_aside_previous_run(out)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    learner = make_learner(config)
    step = episode = 0
    elapsed_wall_s = elapsed_cpu_s = 0.0
    rows: list[dict] = []
    ckpt = latest_checkpoint(out / "checkpoints") if resume else None
    agent_random: dict | None = None
    if ckpt is not None:
        payload = load_checkpoint(ckpt)
        _require_same_run(payload, config, ckpt)
        meta = learner.load_payload(payload)
        agent_random = payload.get("agent_random")          # older checkpoints: none
        step, episode = meta["step"], meta["episode"]
        # the clocks go on from the checkpoint's: wall_s and cpu_s cover the whole run
        elapsed_wall_s, elapsed_cpu_s = meta.get("wall_s", 0.0), meta.get("cpu_s", 0.0)
        # rows after the checkpoint evaluated a trajectory the resumed run does not repeat
        rows = [row for row in read_eval_rows(out / "eval.csv") if row["step"] <= step]
        log.info("resumed from %s at step %d", ckpt, step)
        config = with_trained_delay(config, meta)
    (out / "config.yaml").write_text(yaml.safe_dump(to_dict(config), sort_keys=False))
    agent = build_agent(config, learner)
    agent.step_ref["step"] = step        # a resumed run's exploration noise goes on decaying
    if agent_random is not None:
        agent.set_random_state(agent_random)
    sched = config.schedule
    env = make_env(config)
    runner = make_runner(env, agent.controller, agent.delay_steps, config.task.period_s,
                         agent.plan_times_s if config.inference_jitter else None,
                         config.seed + 10)
    # evaluations and checkpoints at multiples of their period: episodes end where they
    # end, and counting from the actual step would push every later one back
    next_eval = _next_multiple(rows[-1]["step"], sched.eval_every) if rows else 0
    next_ckpt = _next_multiple(step, sched.checkpoint_every)
    t0 = time.perf_counter() - elapsed_wall_s
    cpu0 = time.process_time() - elapsed_cpu_s
    train_return = math.nan
    bar = _progress(progress, sched.total_steps, step)
    counter = {"step": step}

    def on_transition(s, a, r, s2, term):
        learner.observe(s, a, r, s2, term, episode)

    def on_step():
        counter["step"] += 1
        agent.step_ref["step"] = counter["step"]
        learner.after_step(counter["step"])
        if bar is not None:
            bar.update(1)

    evaluations = make_evaluations(config, agent.delay_steps, agent.plan_times_s)
    submitted = len(rows)                      # evaluations so far: the next one's seed
    last_evaluated = rows[-1]["step"] if rows else None

    def collect(wait_before_step: int | None = None) -> None:
        for job, results in evaluations.finished(wait_before_step):
            rows.append(_row(job, results, agent.delay_steps))
            _write_rows(out / "eval.csv", rows)
            if bar is not None:
                bar.set_postfix(eval=f"{rows[-1]['eval_return_mean']:.0f}",
                                last=f"{train_return:.0f}")

    try:
        while True:
            step = counter["step"]
            finished = step >= sched.total_steps
            # the last row always evaluates the final policy (summary's final_eval_return),
            # with final_eval_episodes episodes
            if step >= next_eval or (finished and submitted and last_evaluated != step):
                episodes = sched.final_eval_episodes if finished else sched.eval_episodes
                eval_seed = 10_000 + 97 * submitted
                # at the end this process is free: it plays part of the final evaluation
                evaluations.submit(EvaluationJob(
                    step=step, episodes_trained=episode, wall_s=time.perf_counter() - t0,
                    train_return=train_return, episodes=episodes, seed=eval_seed,
                    weights=snapshot_networks(learner.model, learner.agent)),
                    play_here(config, agent, eval_seed) if finished else None)
                submitted += 1
                last_evaluated = step
                next_eval = _next_multiple(step, sched.eval_every)
            # a checkpoint waits for the rows of the steps before it (see
            # BackgroundEvaluations); the end of the run waits for all of them
            collect(wait_before_step=step + 1 if finished else
                    step if step >= next_ckpt else None)
            done = finished or (
                bool(rows) and 0 < sched.stop_return <= rows[-1]["eval_return_mean"])
            if step >= next_ckpt or done:
                payload = learner.checkpoint_payload(step, episode)
                # what the run adds to the learner's state: the d it planned with (resuming
                # and evaluating keep it, with_trained_delay), the time it has taken so far
                # and the controller's random draws
                payload["meta"].update(delay_steps=int(agent.delay_steps),
                                       wall_s=time.perf_counter() - t0,
                                       cpu_s=time.process_time() - cpu0)
                payload["agent_random"] = agent.random_state()
                save_checkpoint(out / "checkpoints" / f"checkpoint_{step:08d}.pt", payload)
                next_ckpt = _next_multiple(step, sched.checkpoint_every)
            if done:
                break
            result = runner.run_episode(explore=True, seed=episode_seed(config.seed, episode),
                                        on_transition=on_transition, on_step=on_step)
            episode += 1
            train_return = result.episode_return
            if learner.between_episodes(counter["step"]):
                agent.controller.set_networks(learner.model, learner.agent)
            if bar is not None:
                bar.set_postfix(eval=f"{rows[-1]['eval_return_mean']:.0f}" if rows else "-",
                                last=f"{train_return:.0f}", d=agent.delay_steps)
    finally:
        evaluations.close()
    if bar is not None:
        bar.close()
    wall_s = time.perf_counter() - t0
    learning_curve(rows, out / "learning_curve.png", config.algorithm.upper(),
                   config.task.success_return)
    summary = {"algorithm": config.algorithm, "seed": config.seed, "steps": step,
               "episodes": episode, "wall_s": round(wall_s, 1),
               "cpu_s": round(time.process_time() - cpu0, 1),
               "delay_steps": agent.delay_steps,
               "plan_p99_ms": (float(np.percentile(agent.plan_times_s, 99)) * 1e3
                               if agent.plan_times_s else None),
               "steps_to_threshold": steps_to_threshold(rows, config.task.success_return),
               "evaluation_worker_cpu_s": round(evaluations.cpu_s, 1),
               "final_eval_return": rows[-1]["eval_return_mean"],
               "best_eval_return": max(r["eval_return_mean"] for r in rows),
               "learner": dict(vars(learner.stats))}
    (out / "summary.json").write_text(report_json(summary))
    return summary


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every


#: what may differ between a run and its resumption: how long it goes on, how often it
#: reports, how many threads it uses; anything else would be another experiment
_RESUME_MAY_CHANGE = {"torch_threads", "schedule.total_steps", "schedule.eval_every",
                      "schedule.eval_episodes", "schedule.final_eval_episodes",
                      "schedule.checkpoint_every", "schedule.stop_return"}


def _require_same_run(payload: dict, config: RunConfig, ckpt: Path) -> None:
    """Refuse to resume a checkpoint into another experiment (config, algorithm, seed)."""
    # a calibrated d (delay_steps 0) goes on with the d the run was calibrated to
    ignore = ("delay_steps",) if config.delay_steps == 0 else ()
    shown = config_differences(payload.get("config") or {}, config,
                               lambda key: key not in _RESUME_MAY_CHANGE, ignore, shown=4)
    if shown:
        raise ConfigError(f"{ckpt} belongs to another run: {shown}. Resume with the "
                          "configuration it was trained with, or start afresh with --fresh "
                          "(the old run is kept in <output>/previous)")


RUN_FILES = ("checkpoints", "eval.csv", "summary.json", "config.yaml", "learning_curve.png")


def _set_aside_previous_run(out: Path) -> None:
    """A fresh run moves the run it replaces to ``out/previous``, one deep (the run before
    that one goes): left in place, its checkpoints were what the next resume or the demo's
    evaluation picked up, and deleting them would lose a run to one mistyped flag."""
    present = [path for path in (out / name for name in RUN_FILES)
               if path.is_file() or (path.is_dir() and any(path.iterdir()))]
    if not present:
        return
    previous = out / "previous"
    if previous.exists():
        shutil.rmtree(previous)
    previous.mkdir(parents=True)
    for path in present:
        path.rename(previous / path.name)
    log.warning("fresh run: the run it replaces is now in %s", previous)


def steps_to_threshold(rows: list[dict], threshold: float) -> int | None:
    for row in rows:
        if row["eval_return_mean"] >= threshold:
            return int(row["step"])
    return None


def with_trained_delay(config: RunConfig, meta: dict) -> RunConfig:
    """The config with the d a checkpoint's run planned with, where it said 0 (calibrate).

    A policy is judged (and a run goes on) under the d it learned with; calibrating again
    could pick another on a busier or faster machine.
    """
    trained = meta.get("delay_steps")
    if config.delay_steps != 0 or trained is None:   # a fixed d, or an older checkpoint
        return config
    log.info("d = %d, the delay the checkpoint's run was calibrated to", trained)
    return dataclasses.replace(config, delay_steps=int(trained))


#: the twin's seed for `rthcp evaluate`'s episodes: every evaluation of a policy sees the same ones
EVALUATION_SEED = 123_456


def load_policy(checkpoint: str | Path) -> tuple[RunConfig, LearnerCore]:
    """A checkpoint's config (with the d its run planned with) and its loaded learner."""
    payload = load_checkpoint(checkpoint)
    config = from_dict(RunConfig, payload["config"])
    learner = make_learner(config)
    return with_trained_delay(config, learner.load_payload(payload, with_replay=False)), learner


def evaluate(checkpoint: str | Path, episodes: int, output_dir: str | Path,
             seed: int = EVALUATION_SEED, delay_steps: int | None = None,
             worker: bool | None = None) -> dict:
    """Return, swing-up time and rotor deviation over N episodes (Table II) + a trajectory.

    The policy runs under the d it trained with, or under ``delay_steps`` where given: a
    policy trained at one d judged at another tells what it learned from what the delay
    does to it. A second process plays half of the episodes (``worker``; by default where
    this process may use 2 CPUs or more): the same episodes, in about half the time.
    """
    if delay_steps is not None and (isinstance(delay_steps, bool)
                                    or not isinstance(delay_steps, int) or delay_steps < 1):
        raise ConfigError(f"evaluate: delay_steps = {delay_steps!r}: must be an integer "
                          "d >= 1")
    config, learner = load_policy(checkpoint)
    trained_delay = config.delay_steps
    if delay_steps is not None:
        config = dataclasses.replace(config, delay_steps=delay_steps)
    if worker is None:
        worker = len(os.sched_getaffinity(0)) >= 2
    shared = worker and episodes >= 2
    process = None
    if shared and config.delay_steps >= 1 and not config.inference_jitter:
        # it needs nothing build_agent measures, so it starts up beside it
        process = BackgroundEvaluations(config, config.delay_steps, [])
    try:
        agent = build_agent(config, learner)
        if shared and process is None:
            process = BackgroundEvaluations(config, agent.delay_steps, agent.plan_times_s)
    except BaseException:
        if process is not None:
            process.close()
        raise
    results = evaluate_episodes(config, agent, episodes, seed, process)
    per_episode = [dict(episode_metrics(r.states, config.task.period_s),
                        episode_return=r.episode_return, gaps=r.gaps) for r in results]
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    best = int(np.argmax([r.episode_return for r in results]))
    trajectory(results[best].states, results[best].actions, config.task.period_s,
               out / "trajectory.png", f"{config.algorithm.upper()} (episode {best})")
    report = {"checkpoint": str(checkpoint), "episodes": episodes,
              "delay_steps": agent.delay_steps, "trained_delay_steps": trained_delay,
              "return": summarise([e["episode_return"] for e in per_episode]),
              "swing_up_time_s": summarise([e["swing_up_time_s"] for e in per_episode]),
              "rotor_deviation_max_rad": summarise([e["rotor_deviation_max_rad"]
                                                    for e in per_episode]),
              "rotor_deviation_mean_rad": summarise([e["rotor_deviation_mean_rad"]
                                                     for e in per_episode]),
              # how long it stays up after the swing-up: a policy that loses the pendulum
              # and catches it after a full turn still has a short swing-up time
              "upright_fraction": summarise([e["upright_fraction"] for e in per_episode]),
              "gaps": int(sum(e["gaps"] for e in per_episode)),
              "per_episode": per_episode}
    (out / "evaluation.json").write_text(report_json(report))
    return report


def _progress(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)


def _write_rows(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=EVAL_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


#: eval.csv columns that count things (written as integers)
_COUNT_FIELDS = ("step", "episodes", "gaps", "late_plans", "delay_steps")


def read_eval_rows(path: Path) -> list[dict]:
    """A run's eval.csv as rows of numbers ([] when there is none yet); InvalidInput naming
    the line that is not (a hand-edited or foreign file)."""
    if not path.exists():
        return []
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise InvalidInput(f"{path}: cannot be read ({err})") from None
    columns = reader.fieldnames or []
    if rows and not {"step", "eval_return_mean"} <= set(columns):
        raise InvalidInput(f"{path}: no step or eval_return_mean column (columns {columns}): "
                           "not an eval.csv of rthcp train")
    numbers = []
    for line, row in enumerate(rows, start=2):           # line 1 is the header
        try:
            numbers.append({k: int(float(v)) if k in _COUNT_FIELDS else float(v)
                            for k, v in row.items()})
        except (TypeError, ValueError):
            raise InvalidInput(f"{path} line {line}: {dict(row)!r} is not all numbers "
                               "(not an eval.csv of rthcp train?)") from None
    return numbers
