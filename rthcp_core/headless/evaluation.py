"""Evaluation episodes of a training run, in line or in a second process beside it.

Each evaluation episode is a function of the weights and of its own seed alone: before it
starts, the planner's sampling and the T_i draws restart from streams keyed by the run's
seed and the episode's (``play_episodes``). The training's random streams never see it,
so an evaluation run in a worker process, on the core the single-threaded training leaves
idle, writes the rows an evaluation in line writes, and the training goes on exactly as it
would have. And the episodes of one evaluation can be shared out: where this process has
nothing else to do (the run's final evaluation, ``rthcp evaluate``), it plays half of
them while the worker plays the other half.

Why a process: on 2 cores the noise-free episodes are a third of a 20k-step run's wall
time (25,000 plans), and they need nothing from the training but a copy of the weights.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from rthcp_core.agent.controllers import (EXPLORATION_SEED_OFFSET, PLANNER_SEED_OFFSET,
                                          make_controller)
from rthcp_core.agent.methods import fresh_networks, load_snapshot
from rthcp_core.config import RunConfig, from_dict, to_dict
from rthcp_core.headless.runner import EpisodeResult, make_runner
from rthcp_core.system.twin import make_env

#: keys that set the streams of an evaluation episode apart from each other
_PLANNER_STREAM, _JITTER_STREAM = 0, 1

#: plays evaluation episodes (indices into the evaluation) in this process, returning them
PlayHere = Callable[[range], list[EpisodeResult]]


@dataclass
class EvaluationJob:
    """One evaluation: the training's step and clock at the time, and the weights then."""
    step: int
    episodes_trained: int
    wall_s: float
    train_return: float
    episodes: int
    seed: int
    weights: bytes


def worker_share(episodes: int) -> range:
    """The episodes the worker plays when this process plays the rest (the first half:
    the worker is the one that may still be busy, or starting up)."""
    return range(episodes // 2)


def _stream_seed(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


def play_episodes(config: RunConfig, controller, delay_steps: int, plan_times_s: list[float],
                  env, seed: int, episodes: range) -> list[EpisodeResult]:
    """Noise-free episodes ``seed + i`` for ``i`` in ``episodes``, on twin seed ``seed + i``.

    The controller's streams are reseeded from (run seed, episode seed) before each one,
    and with inference jitter T_i is drawn by a stream keyed the same way, so an episode
    is the same whichever controller with these weights plays it, in whichever process,
    and whatever was played before it. The caller keeps what the controller's streams
    held before, where it still needs them.
    """
    jitter = plan_times_s if config.inference_jitter else None
    results = []
    for i in episodes:
        episode_seed = seed + i
        controller.rng = np.random.default_rng(
            [config.seed + EXPLORATION_SEED_OFFSET, episode_seed])
        if controller.planner is not None:
            controller.planner.generator.manual_seed(_stream_seed(
                config.seed + PLANNER_SEED_OFFSET, episode_seed, _PLANNER_STREAM))
        runner = make_runner(env, controller, delay_steps, config.task.period_s, jitter,
                             _stream_seed(episode_seed, _JITTER_STREAM))
        results.append(runner.run_episode(explore=False, seed=episode_seed))
    return results


class Evaluator:
    """Noise-free episodes with the weights of a snapshot, on a twin and planner of its own."""

    def __init__(self, config: RunConfig, delay_steps: int,
                 plan_times_s: list[float] | None = None):
        self.config = config
        self.delay_steps = delay_steps
        self.plan_times_s = list(plan_times_s or [])
        self.model, self.agent = fresh_networks(config, seed_model=False)
        self.controller = make_controller(config, self.model, self.agent,
                                          training_step=lambda: 0)
        self.controller.warmup(delay_steps)

    def run(self, weights: bytes, episodes: range, seed: int) -> list[EpisodeResult]:
        load_snapshot(self.model, self.agent, weights)
        self.controller.set_networks(self.model, self.agent)
        return play_episodes(self.config, self.controller, self.delay_steps,
                             self.plan_times_s, make_env(self.config), seed, episodes)


class InlineEvaluations:
    """Evaluations run at once, in this process (``schedule.background_eval: false``, and
    runs that stop at a return: they must know the result before the next episode)."""

    def __init__(self, config: RunConfig, delay_steps: int, plan_times_s: list[float]):
        self._evaluator = Evaluator(config, delay_steps, plan_times_s)
        self._done: deque = deque()
        self.cpu_s = 0.0          # counted in the training process's own CPU time

    def submit(self, job: EvaluationJob, play_here: PlayHere | None = None) -> None:
        """Plays the whole evaluation here, now (``play_here`` is not needed)."""
        self._done.append((job, self._evaluator.run(job.weights, range(job.episodes),
                                                    job.seed)))

    def finished(self, wait_before_step: int | None = None) -> list:
        """The (job, episodes) pairs done since the last call, in submission order."""
        done, self._done = list(self._done), deque()
        return done

    def close(self) -> None:
        pass


class EvaluationFailed(RuntimeError):
    """The evaluation worker raised or died; the message carries its reason."""


def _serve(commands: Connection, answers: Connection) -> None:
    """The worker: build an Evaluator from the first message, then evaluate each job it is
    sent until ``None`` (or until the training process's end of the pipe closes)."""
    torch.set_num_threads(1)
    try:
        config_dict, delay_steps, plan_times_s = commands.recv()
        evaluator = Evaluator(from_dict(RunConfig, config_dict), delay_steps, plan_times_s)
        answers.send(("ready", None, 0.0))
        while (job := commands.recv()) is not None:
            cpu0 = time.process_time()
            results = evaluator.run(job["weights"], range(*job["episodes"]), job["seed"])
            answers.send(("done", results, time.process_time() - cpu0))
    except (EOFError, KeyboardInterrupt):
        pass                                   # the training process went away
    except Exception:                          # noqa: BLE001 - reported to the trainer
        answers.send(("error", traceback.format_exc(limit=8), 0.0))


class BackgroundEvaluations:
    """Evaluations in one worker process, in submission order, beside the training.

    The worker is a fresh interpreter (``python -m rthcp_core.headless.evaluation``), not a
    multiprocessing child: those re-run the caller's main script, and a script calling
    ``train()`` without a ``__main__`` guard would start training again inside it.

    A job is sent only to a worker that waits for one (it said "ready", or answered the
    job before), so the training never blocks on a full pipe while the worker starts up
    or plays episodes. ``finished(wait_before_step=s)`` blocks until every job of a step
    before ``s`` is done: a checkpoint is written only once the rows it should hold exist,
    so a resumed run misses none (an evaluation at the checkpoint's own step is redone at
    the resume, with the same weights and seed, if it had not finished).
    """

    def __init__(self, config: RunConfig, delay_steps: int, plan_times_s: list[float]):
        command_read, command_write = os.pipe()
        answer_read, answer_write = os.pipe()
        env = dict(os.environ)
        package_root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(
            [package_root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        self._process = subprocess.Popen(
            [sys.executable, "-m", "rthcp_core.headless.evaluation", str(command_read),
             str(answer_write)], pass_fds=(command_read, answer_write), env=env)
        os.close(command_read)
        os.close(answer_write)
        self._commands = Connection(command_write, readable=False)
        self._answers = Connection(answer_read, writable=False)
        # submitted, no answer read yet: (job, the worker's share, what was played here)
        self._queue: deque[tuple[EvaluationJob, range, list[EpisodeResult]]] = deque()
        self._sent = 0                # of those, sent to the worker (the first, or none)
        self._worker_waits = False    # the worker is idle, waiting for a job
        self._answered: list = []     # (job, episodes) read, not yet returned by finished()
        self.cpu_s = 0.0              # the worker's CPU time on jobs
        self._send((to_dict(config), delay_steps, list(plan_times_s)))

    def submit(self, job: EvaluationJob, play_here: PlayHere | None = None) -> None:
        """Queue ``job`` for the worker. With ``play_here`` (this process is free: the
        run's final evaluation), the worker gets ``worker_share`` of the episodes and
        ``play_here`` plays the rest at once; the row waits for both, in episode order."""
        share = range(job.episodes) if play_here is None else worker_share(job.episodes)
        played_here: list[EpisodeResult] = []
        self._queue.append((job, share, played_here))
        self._hand_out()
        if play_here is not None:
            # the worker should be on its share while this process plays: wait until it
            # has it (it may be starting, or on the jobs before: their answers are kept)
            while self._sent < len(self._queue):
                self._take_answer()
            played_here.extend(play_here(range(share.stop, job.episodes)))

    def pending(self) -> int:
        return len(self._queue)

    def finished(self, wait_before_step: int | None = None) -> list:
        while self._queue and (self._answers.poll() or (
                wait_before_step is not None and self._queue[0][0].step < wait_before_step)):
            self._take_answer()
        done, self._answered = self._answered, []
        return done

    def _take_answer(self) -> None:
        """Read the worker's next message (blocking) and give it its next job."""
        results = self._receive()
        self._worker_waits = True
        if results is not None:                    # else the worker's "ready"
            job, _, played_here = self._queue.popleft()
            self._answered.append((job, results + played_here))
            self._sent -= 1
        self._hand_out()

    def _hand_out(self) -> None:
        if self._worker_waits and len(self._queue) > self._sent:
            job, share, _ = self._queue[self._sent]
            self._send({"weights": job.weights, "episodes": (share.start, share.stop),
                        "seed": job.seed})
            self._sent += 1
            self._worker_waits = False

    def close(self) -> None:
        """Stop the worker (after the job it is on, or at once if it does not stop)."""
        try:
            self._commands.send(None)
        except OSError:
            pass
        self._commands.close()
        try:
            self._process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._answers.close()

    def _send(self, message: Any) -> None:
        try:
            self._commands.send(message)
        except OSError as err:
            raise EvaluationFailed(f"the evaluation worker is gone ({err}; exit code "
                                   f"{self._process.poll()})") from None

    def _receive(self) -> list[EpisodeResult] | None:
        """A job's episodes, or None for the worker's "ready" once it is built."""
        try:
            kind, payload, cpu_s = self._answers.recv()
        except (EOFError, OSError):
            raise EvaluationFailed("the evaluation worker died (exit code "
                                   f"{self._process.wait()}) before it answered") from None
        if kind == "error":
            raise EvaluationFailed(f"evaluation failed in the worker:\n{payload}")
        self.cpu_s += cpu_s
        return payload


def evaluate_beside(evaluations: BackgroundEvaluations, weights: bytes, seed: int,
                    episodes: int, play_here: PlayHere) -> list[EpisodeResult]:
    """One evaluation shared between a worker of its own (closed here) and ``play_here``."""
    try:
        evaluations.submit(EvaluationJob(step=0, episodes_trained=0, wall_s=0.0,
                                         train_return=float("nan"), episodes=episodes,
                                         seed=seed, weights=weights), play_here)
        [(_, results)] = evaluations.finished(wait_before_step=1)
    finally:
        evaluations.close()
    return results


def make_evaluations(config: RunConfig, delay_steps: int, plan_times_s: list[float]):
    """The run's evaluations: in a worker process unless configured in line or the run
    stops at a return (the stop must come at the evaluation that reached it)."""
    background = config.schedule.background_eval and config.schedule.stop_return <= 0
    kind = BackgroundEvaluations if background else InlineEvaluations
    return kind(config, delay_steps, plan_times_s)


if __name__ == "__main__":       # the worker of BackgroundEvaluations
    # through the imported module, so what it sends pickles as rthcp_core.headless.evaluation's
    from rthcp_core.headless import evaluation
    evaluation._serve(Connection(int(sys.argv[1]), writable=False),
                      Connection(int(sys.argv[2]), readable=False))
