"""Evaluation episodes of a training run, in line or in a second process beside it.

An evaluation is a function of the weights it is given and its seed alone: it plans with
a controller of its own, whose sampling restarts from the run's planner seed each time (as
a freshly loaded checkpoint's does in ``rthcp evaluate``). The training's random streams
never see it, so an evaluation run in a worker process, on the core the single-threaded
training leaves idle, writes the rows an evaluation in line writes, and the training goes
on exactly as it would have.

Why a process: on 2 cores the noise-free episodes are a third of a 20k-step run's wall
time (25,000 plans), and they need nothing from the training but a copy of the weights.
"""
from __future__ import annotations

import io
import os
import subprocess
import sys
import time
import traceback
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rthcp_core.config import RunConfig, from_dict, to_dict
from rthcp_core.controllers import (EXPLORATION_SEED_OFFSET, PLANNER_SEED_OFFSET,
                                    make_controller)
from rthcp_core.model import make_model
from rthcp_core.runner import EpisodeResult, make_runner
from rthcp_core.td3 import TD3Agent
from rthcp_core.twin import make_env

#: the agent's networks an evaluation plans with (the targets and optimisers stay behind)
_EVALUATED_NETS = ("actor", "critic1", "critic2")


@dataclass(frozen=True)
class EpisodeOutcome:
    """What an evaluation row needs of one episode."""
    episode_return: float
    gaps: int
    late_plans: int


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


def snapshot_weights(model: torch.nn.Module, agent: TD3Agent) -> bytes:
    """The model's and the policy's weights, serialised (a copy: training goes on)."""
    buffer = io.BytesIO()
    torch.save({"model": model.state_dict(),
                "agent": {name: getattr(agent, name).state_dict() for name in _EVALUATED_NETS}},
               buffer)
    return buffer.getvalue()


class Evaluator:
    """Noise-free episodes with the weights of a snapshot, on a twin and planner of its own."""

    def __init__(self, config: RunConfig, delay_steps: int,
                 plan_times_s: list[float] | None = None):
        self.config = config
        self.delay_steps = delay_steps
        self.plan_times_s = list(plan_times_s or [])
        self.model = make_model(config.model, config.physics, config.task)
        self.agent = TD3Agent(config.td3, config.seed)
        self.controller = make_controller(config, self.model, self.agent,
                                          training_step=lambda: 0)
        self.controller.warmup(delay_steps)

    def run(self, weights: bytes, episodes: int, seed: int) -> list[EpisodeOutcome]:
        state = torch.load(io.BytesIO(weights), weights_only=True)
        self.model.load_state_dict(state["model"])
        for name in _EVALUATED_NETS:
            getattr(self.agent, name).load_state_dict(state["agent"][name])
        self.controller.set_networks(self.model, self.agent)
        # every evaluation starts the streams where a freshly built controller has them
        self.controller.rng = np.random.default_rng(self.config.seed + EXPLORATION_SEED_OFFSET)
        if self.controller.planner is not None:
            self.controller.planner.generator.manual_seed(self.config.seed
                                                          + PLANNER_SEED_OFFSET)
        results = run_episodes(self.config, self.controller, self.delay_steps,
                               self.plan_times_s, make_env(self.config), episodes, seed)
        return [EpisodeOutcome(r.episode_return, r.gaps, r.late_plans) for r in results]


def run_episodes(config: RunConfig, controller, delay_steps: int, plan_times_s: list[float],
                 env, episodes: int, seed: int) -> list[EpisodeResult]:
    """``episodes`` noise-free episodes from twin seeds ``seed``, ``seed + 1``, ...; with
    inference jitter, T_i is drawn from ``plan_times_s`` by a stream seeded with ``seed``."""
    runner = make_runner(env, controller, delay_steps, config.task.period_s,
                         plan_times_s if config.inference_jitter else None, seed)
    return [runner.run_episode(explore=False, seed=seed + i) for i in range(episodes)]


class InlineEvaluations:
    """Evaluations run at once, in this process (``schedule.background_eval: false``, and
    runs that stop at a return: they must know the result before the next episode)."""

    def __init__(self, config: RunConfig, delay_steps: int, plan_times_s: list[float]):
        self._evaluator = Evaluator(config, delay_steps, plan_times_s)
        self._done: deque = deque()
        self.cpu_s = 0.0          # counted in the training process's own CPU time

    def submit(self, job: EvaluationJob) -> None:
        self._done.append((job, self._evaluator.run(job.weights, job.episodes, job.seed)))

    def finished(self, wait_before_step: int | None = None) -> list:
        """The (job, outcomes) pairs done since the last call, in submission order."""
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
            outcomes = evaluator.run(job["weights"], job["episodes"], job["seed"])
            answers.send(("done", outcomes, time.process_time() - cpu0))
    except (EOFError, KeyboardInterrupt):
        pass                                   # the training process went away
    except Exception:                          # noqa: BLE001 - reported to the trainer
        answers.send(("error", traceback.format_exc(limit=8), 0.0))


class BackgroundEvaluations:
    """Evaluations in one worker process, in submission order, beside the training.

    The worker is a fresh interpreter (``python -m rthcp_core.evaluation``), not a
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
            [sys.executable, "-m", "rthcp_core.evaluation", str(command_read),
             str(answer_write)], pass_fds=(command_read, answer_write), env=env)
        os.close(command_read)
        os.close(answer_write)
        self._commands = Connection(command_write, readable=False)
        self._answers = Connection(answer_read, writable=False)
        self._queue: deque[EvaluationJob] = deque()   # submitted, no answer read yet
        self._sent = 0                # of those, sent to the worker (the first, or none)
        self._worker_waits = False    # the worker is idle, waiting for a job
        self.cpu_s = 0.0              # the worker's CPU time on jobs
        self._send((to_dict(config), delay_steps, list(plan_times_s)))

    def submit(self, job: EvaluationJob) -> None:
        self._queue.append(job)
        self._hand_out()

    def pending(self) -> int:
        return len(self._queue)

    def finished(self, wait_before_step: int | None = None) -> list:
        done = []
        while self._queue:
            must_wait = wait_before_step is not None and self._queue[0].step < wait_before_step
            if not must_wait and not self._answers.poll():
                break
            outcomes = self._receive()
            self._worker_waits = True
            if outcomes is not None:               # else the worker's "ready"
                done.append((self._queue.popleft(), outcomes))
                self._sent -= 1
            self._hand_out()
        return done

    def _hand_out(self) -> None:
        if self._worker_waits and len(self._queue) > self._sent:
            job = self._queue[self._sent]
            self._send({"weights": job.weights, "episodes": job.episodes, "seed": job.seed})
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

    def _receive(self) -> list[EpisodeOutcome] | None:
        """A job's outcomes, or None for the worker's "ready" once it is built."""
        try:
            kind, payload, cpu_s = self._answers.recv()
        except (EOFError, OSError):
            raise EvaluationFailed("the evaluation worker died (exit code "
                                   f"{self._process.wait()}) before it answered") from None
        if kind == "error":
            raise EvaluationFailed(f"evaluation failed in the worker:\n{payload}")
        self.cpu_s += cpu_s
        return payload


def make_evaluations(config: RunConfig, delay_steps: int, plan_times_s: list[float]):
    """The run's evaluations: in a worker process unless configured in line or the run
    stops at a return (the stop must come at the evaluation that reached it)."""
    background = config.schedule.background_eval and config.schedule.stop_return <= 0
    kind = BackgroundEvaluations if background else InlineEvaluations
    return kind(config, delay_steps, plan_times_s)


if __name__ == "__main__":       # the worker of BackgroundEvaluations
    # through the imported module, so what it sends pickles as rthcp_core.evaluation's
    from rthcp_core import evaluation
    evaluation._serve(Connection(int(sys.argv[1]), writable=False),
                      Connection(int(sys.argv[2]), readable=False))
