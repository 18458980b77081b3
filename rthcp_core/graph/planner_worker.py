"""The planner node's work without ROS: the decision worker, the checkpoint loader, the
choice of d at start-up and the counters the node reports.

``PlannerWorker`` takes the accepted joint states and episode records (plain values) and
publishes plans through a callable, so a plain-Python test drives it as the node does. Two
threads run it: the worker takes one decision at a time from its job slot (the newest
decision the ``PlannerLogic`` schedule handed out) and publishes the plan stamped with the
state's stamp; the loader reads an announced checkpoint and stages its networks, which the
worker swaps in between two decisions, never during one. A checkpoint it cannot use is
refused with a warning naming it, and the old weights stay.

What needs ROS comes in as arguments: ``publish(stamp_ns, points)`` with the plan's
(time_from_start_s, effort_v) points, a ``logger`` (``graph.threads.Logger``: the node's),
and ``request_exit(reason)`` when a thread dies (an error outside one
decision): a planner that no longer plans, or no longer takes new weights, must not look
healthy.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from rthcp_core.agent.controllers import make_controller
from rthcp_core.agent.methods import fresh_networks
from rthcp_core.config import HORIZON_FIELDS, ConfigError, RunConfig
from rthcp_core.graph.diagnostics import Rolling
from rthcp_core.graph.node_params import PlannerParams
from rthcp_core.graph.planner_logic import DecisionJob, PlannerLogic, networks_from_payload
from rthcp_core.graph.threads import Logger, RequestExit, start_thread
from rthcp_core.messages import EpisodeEvent, plan_points
from rthcp_core.storage.checkpoint import CheckpointError, load_checkpoint
from rthcp_core.validation import InvalidInput

#: ``publish(stamp_ns, points)``: the plan from the state stamped ``stamp_ns``, as
#: (time_from_start_s, effort_v) points
Publish = Callable[[int, Sequence[tuple[float, float]]], None]
#: ``(model, agent, training_step) -> controller``: ``make_controller`` for the run
ControllerFactory = Callable[[Any, Any, Callable[[], int]], Any]
#: ``calibrate.decision_times``: T_i (s) of timed decisions
DecisionTimes = Callable[..., Sequence[float]]

#: the graph's other nodes start at the same time: calibration attempts are spread out
CALIBRATION_PAUSE_S = 2.0


def start_networks(run: RunConfig, checkpoint: str) -> tuple[Any, Any, int, int]:
    """(model, agent, checkpoint version, learner step) to plan with from the start.

    With a ``checkpoint`` file, its networks (refused as a ConfigError naming the file when
    it cannot be read or was trained under another configuration: the node must not start
    on weights other than the ones it was given); without one, untrained networks seeded
    from the run, version -1.
    """
    if not checkpoint:
        return (*fresh_networks(run), -1, 0)
    try:
        model, agent, meta = networks_from_payload(load_checkpoint(checkpoint), expected=run)
    except (CheckpointError, InvalidInput, ConfigError) as err:
        raise ConfigError(f"checkpoint = {checkpoint!r}: {err}") from None
    return model, agent, int(meta.get("version", 0)), int(meta.get("step", 0))


def choose_delay(run: RunConfig, controller: Any, plans: int, margin: float, logger: Logger,
                 times: DecisionTimes | None = None,
                 pause_s: float = CALIBRATION_PAUSE_S) -> int:
    """d for the live graph: 1 for TD3 (RunConfig refuses d > 1 there), the run's
    ``delay_steps`` when it fixes one, otherwise H_e,min(margin x T_i p99) of ``plans``
    decisions timed with ``controller`` (``times``: ``calibrate.decision_times``), measured
    again ``pause_s`` later when a stall made the plan horizon too short."""
    if run.algorithm == "td3":
        return 1
    if run.delay_steps > 0:             # RunConfig refuses d > the method's H^p
        logger.info(f"d = {run.delay_steps} (fixed by delay_steps)")
        return run.delay_steps
    from rthcp_core.headless.calibrate import (calibrated_delay, decision_times, format_table,
                                               table_row)
    times = decision_times if times is None else times
    cfg, period_s, horizon = run.planner, run.task.period_s, run.plan_horizon
    settings = (f"P={cfg.population} I={cfg.iterations} threads={cfg.threads} "
                f"dtype={cfg.dtype}" if run.algorithm == "rthcp" else run.algorithm)

    def measure() -> dict:
        row = table_row(times(controller, n=plans, pending_steps=2, warmup=5, seed=run.seed),
                        horizon, period_s)
        logger.info(f"calibration (Table I), {settings}, {row['n']} plans:\n"
                    f"{format_table([row])}")
        return row

    d, _ = calibrated_delay(measure, horizon, period_s, margin, pause_s=pause_s,
                            horizon_name=HORIZON_FIELDS[run.algorithm])
    logger.info(f"-> d = H_e,min({margin} x T_i p99) = {d} ({d * period_s * 1e3:.0f} ms)")
    return d


@dataclass
class _Job:
    """A decision handed to the worker, with the state it plans from."""

    decision: DecisionJob
    stamp_ns: int
    state: np.ndarray


@dataclass(frozen=True)
class _Staged:
    """Networks the loader read, waiting for the worker to swap them in."""

    model: Any
    agent: Any
    version: int
    step: int
    path: str


class PlannerWorker:
    """The planner node's decisions, weight swaps and counters, without ROS.

    ``on_state`` / ``on_episode`` / ``announce`` run in the node's callbacks and never wait
    for a decision; ``start`` runs the worker and the loader threads, ``stop`` ends them.
    The mirror of the executor's buffer uses its fallback, 0 V (ExecutorParams refuses any
    other). Exploration noise is on in training episodes only (the episode records say
    which; ``params.explore_without_episode`` before the first); its schedule goes on from
    the learner's step of the weights planned with, or from the training states seen here,
    whichever is further.
    """

    def __init__(self, run: RunConfig, params: PlannerParams, publish: Publish, logger: Logger,
                 request_exit: RequestExit, controller_for: ControllerFactory | None = None,
                 times: DecisionTimes | None = None) -> None:
        self.run = run
        self.params = params
        self.period_s = run.task.period_s
        self._publish = publish
        self.log = logger
        self._request_exit = request_exit
        # version -1: the initial, untrained networks; learner_step: that checkpoint's step
        model, agent, self.version, self.learner_step = start_networks(run, params.checkpoint)
        self.train_ticks = 0                 # training-episode states seen (noise schedule)
        if controller_for is None:
            self.controller = make_controller(run, model, agent, self.training_step)
        else:
            self.controller = controller_for(model, agent, self.training_step)
        self.hybrid = self.controller.planner
        self.plan_times_ms = Rolling()
        self.delay_steps = choose_delay(run, self.controller, params.calibration_plans,
                                        params.calibration_margin, logger, times)
        self.warm_up()

        self.logic = PlannerLogic(self.delay_steps, self.period_s, fallback_action=0.0)
        self.schedule = self.logic.schedule
        self.explore = params.explore_without_episode
        self.swaps = 0
        self.swap_failures = 0
        self.decision_failures = 0           # decisions that raised (no plan was sent)
        self.load_ms = Rolling()
        self._job: _Job | None = None
        self._newest: tuple[int, np.ndarray] | None = None   # newest state (a late start)
        self._planned_generation = 0         # episode of the last decision (warm start)
        self._staged: _Staged | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._load_queue: list[str] = []
        self._load_cond = threading.Condition()
        self._threads: list[threading.Thread] = []

    def training_step(self) -> int:
        """The exploration noise schedule's step."""
        return max(self.train_ticks, self.learner_step)

    def warm_up(self, plans: int = 10) -> None:
        """Throw-away decisions before the node subscribes: torch's first calls are several
        times slower, and a slow first plan on the live graph would be a gap. Logged before
        and after: with torch.compile the first plan at a new d compiles it, which takes a
        minute or more on a small CPU while the executor plays 0 V."""
        compiles = self.run.algorithm == "rthcp" and self.run.planner.torch_compile
        self.log.info(f"warming up at d = {self.delay_steps}: {plans} throw-away plans"
                      + (" (the first compiles the plan for this d unless it is cached: "
                         "about a minute on a 2-core CPU)" if compiles else ""))
        t0 = time.perf_counter()
        for _ in range(plans):
            self.controller.warmup(self.delay_steps)
        self.log.info(f"warm-up done in {time.perf_counter() - t0:.1f} s: planning at "
                      f"d = {self.delay_steps}")

    # ---------------------------------------------------------------- inputs

    def on_state(self, stamp_ns: int, state: np.ndarray) -> None:
        """An accepted joint state: counts its tick, hands a decision to the worker when
        one starts at it."""
        with self._cond:
            decision = self.logic.on_state(stamp_ns)
            self._newest = (stamp_ns, state)
            self._hand_over(decision)
        if self.explore and self.logic.in_episode:
            self.train_ticks += 1

    def on_episode(self, event: EpisodeEvent) -> None:
        """An episode record: a start says whether to explore, and a start record that
        comes after its start state makes the decision from that state now."""
        with self._cond:
            applied = self.logic.on_episode(event)
            if applied and event.event == "start":
                self.explore = not event.evaluation
            self._hand_over(self.logic.decide_at_late_start())

    def announce(self, path: str) -> None:
        """A checkpoint file to load; only the newest announced one matters."""
        with self._load_cond:
            self._load_queue[:] = [path]
            self._load_cond.notify()

    def _hand_over(self, decision: DecisionJob | None) -> None:
        """Give the worker a decision to plan from the newest state (the caller holds
        ``_cond``)."""
        if decision is not None and self._newest is not None:
            self._job = _Job(decision, *self._newest)
            self._cond.notify()

    # ---------------------------------------------------------------- threads

    def start(self) -> None:
        """Start the worker and the loader threads (after the node's realtime priority is
        set: they inherit it)."""
        self._threads = [
            start_thread(self.work, "planner-worker", self.log, self._request_exit),
            start_thread(self.load_loop, "planner-loader", self.log, self._request_exit)]

    def stop(self, timeout_s: float = 2.0) -> None:
        """End both threads, waiting up to ``timeout_s`` for each."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        with self._load_cond:
            self._load_cond.notify_all()
        for thread in self._threads:
            thread.join(timeout=timeout_s)

    def load_loop(self) -> None:
        """The loader thread: each announced checkpoint is loaded (``load``) until ``stop``."""
        while not self._stop.is_set():
            with self._load_cond:
                while not self._load_queue and not self._stop.is_set():
                    self._load_cond.wait(0.5)
                if self._stop.is_set():
                    return
                path = self._load_queue.pop()
            self.load(path)

    def load(self, path: str) -> bool:
        """Read the checkpoint at ``path`` and stage its networks for the worker; False,
        with a warning naming the file and counted in ``swap_failures``, for any file it
        cannot use (the old weights stay, the loader goes on)."""
        t0 = time.perf_counter()
        try:
            model, agent, meta = networks_from_payload(load_checkpoint(path),
                                                       expected=self.run)
        except Exception as err:  # noqa: BLE001 - any bad file: old weights, node alive
            self.swap_failures += 1
            self.log.warning(f"checkpoint {path} not loaded, keeping version "
                             f"{self.version}: {type(err).__name__}: {err}")
            return False
        self.load_ms.add((time.perf_counter() - t0) * 1e3)
        with self._cond:
            self._staged = _Staged(model, agent, int(meta.get("version", 0)),
                                   int(meta.get("step", 0)), path)
            self._cond.notify()
        return True

    def work(self) -> None:
        """The worker thread: one decision at a time from the job slot; staged networks go
        in before the next decision, or at once while idle."""
        while not self._stop.is_set():
            with self._cond:
                while self._job is None and self._staged is None and not self._stop.is_set():
                    self._cond.wait(0.5)
                if self._stop.is_set():
                    return
                job, self._job = self._job, None
            if job is None:                  # idle: new weights can go in right away
                self._swap_if_staged()
                continue
            try:
                self._decide(job)
            except Exception as err:  # noqa: BLE001 - log, keep the node alive, no plan sent
                self.decision_failures += 1
                self.log.error(f"decision at tick {job.decision.tick} failed: "
                               f"{type(err).__name__}: {err}")
            finally:
                with self._cond:
                    self.schedule.done()

    def _swap_if_staged(self) -> None:
        with self._cond:
            staged, self._staged = self._staged, None
        if staged is None:
            return
        self.controller.set_networks(staged.model, staged.agent)
        self.version, self.learner_step = staged.version, staged.step
        self.swaps += 1
        self.log.info(f"planning with checkpoint version {staged.version} ({staged.path})")

    def _decide(self, job: _Job) -> None:
        self._swap_if_staged()               # between decisions only
        decision, d = job.decision, self.delay_steps
        pending = self.logic.pending(decision)
        if pending is None:                  # from the previous episode's states: skipped
            return
        if decision.generation != self._planned_generation:   # a new episode: no warm start
            self._planned_generation = decision.generation
            self.controller.reset()
        t0 = time.perf_counter()
        actions = np.asarray(self.controller.decide(job.state, pending, self.explore,
                                                    start_tick=decision.tick + d),
                             dtype=float).reshape(-1)
        self.plan_times_ms.add((time.perf_counter() - t0) * 1e3)
        if not self.logic.record_plan(decision, actions):   # an episode started meanwhile
            return
        self._publish(job.stamp_ns, plan_points(actions, d, self.period_s,
                                                self.run.task.max_voltage_v))

    # ---------------------------------------------------------------- reporting

    def values(self, realtime: bool, plan_subscribers: int, states_refused: int) -> dict:
        """The /diagnostics and SUMMARY values; the node adds what only it knows (its
        realtime priority, the plan topic's subscribers, the joint states it refused)."""
        return {"algorithm": self.run.algorithm, "d": self.delay_steps,
                "realtime": realtime, "plan_subscribers": plan_subscribers,
                "horizon": self.run.plan_horizon,
                "compiled": self.hybrid is not None and self.hybrid.compiled,
                "compile_error": (self.hybrid.compile_error or "") if self.hybrid else "",
                "t_i_ms_p50": self.plan_times_ms.percentile(50),
                "t_i_ms_p99": self.plan_times_ms.percentile(99),
                "t_i_ms_max": self.plan_times_ms.max(),
                "decisions": self.schedule.decisions - self.logic.stale_decisions,
                "stale_decisions": self.logic.stale_decisions,
                "late_decisions": self.schedule.late,
                "decision_failures": self.decision_failures,
                "explore": self.explore, "active": self.logic.in_episode,
                "noise_std": self.controller.noise_std() if self.explore else 0.0,
                "checkpoint_version": self.version, "swaps": self.swaps,
                "swap_failures": self.swap_failures,
                "checkpoint_load_ms_max": self.load_ms.max(),
                "states_refused": states_refused, "ticks": self.logic.tick + 1}
