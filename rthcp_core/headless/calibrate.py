"""Inference-time calibration: T_i per planning horizon and the execution horizon it forces.

The paper (Sec. IV-A, Table I) measures T_i for the chosen H^p and sets
H_e,min = int(T_i / dt) + 1, the fewest buffered actions that keep the robot fed while the
next plan is computed. Here T_i is taken at its 99th percentile, not its mean: a plan that
outlasts H_e periods arrives late and the executor plays the fallback (a gap), so the
buffer has to cover nearly every inference, not the typical one. The mean-based value the
paper's table shows is reported beside it.

``bench_plan`` is the planner's speed check (``rthcp bench plan`` prints it as JSON): the
planner is timed against its own floor, the bare network evaluation
3 x (actor + critic1 + critic2) on P states, in the same run and interleaved, so machine
load moves both and the ratio stays meaningful on a shared machine.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import platform
import time
from typing import Any, Callable, Protocol, Sequence

import numpy as np
import torch

from rthcp_core.agent.planner import HybridPlanner
from rthcp_core.config import (ConfigError, FurutaParams, ModelConfig, PlannerConfig, TaskConfig,
                               TD3Config)
from rthcp_core.validation import InvalidInput

#: tolerance on T_i / dt so a T_i that is an exact multiple of dt is not floored one short
_RATIO_EPS = 1e-9


def he_min(t_i_s: float, period_s: float) -> int:
    """H_e,min = int(T_i / dt) + 1 (paper Sec. IV-A): e.g. 36 ms at 20 ms -> 2, 40 ms -> 3."""
    real = (int, float, np.integer, np.floating)       # a numpy percentile is a number too
    if not (isinstance(t_i_s, real) and not isinstance(t_i_s, bool)
            and math.isfinite(t_i_s) and t_i_s >= 0):
        raise InvalidInput(f"t_i_s = {t_i_s!r}: must be a finite time >= 0")
    if not (isinstance(period_s, real) and not isinstance(period_s, bool)
            and math.isfinite(period_s) and period_s > 0):
        raise InvalidInput(f"period_s = {period_s!r}: must be a finite period > 0")
    return int(math.floor(t_i_s / period_s + _RATIO_EPS)) + 1


def _summary_ms(times_s: Sequence[float]) -> dict[str, float]:
    ms = np.asarray(times_s, dtype=float) * 1e3
    return {"mean_ms": float(ms.mean()), "std_ms": float(ms.std()),
            "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def _states(n: int, seed: int) -> np.ndarray:
    """Plan inputs spread over the task's state space (angles anywhere, moderate rates)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-np.pi, np.pi, n),
                            rng.normal(0, 3, n), rng.normal(0, 6, n)])


PlannerFactory = Callable[[int], HybridPlanner]


def _factory(planner: HybridPlanner | PlannerFactory) -> PlannerFactory:
    if isinstance(planner, HybridPlanner):
        base = planner

        def make(horizon: int) -> HybridPlanner:
            cfg = dataclasses.replace(base.cfg, horizon=horizon)
            return HybridPlanner(base.model, base.agent, cfg, base.task, base.seed)
        return make
    if callable(planner):
        return planner
    raise InvalidInput(f"planner = {planner!r}: need a HybridPlanner or horizon -> planner")


class _Deciding(Protocol):
    def decide(self, state: np.ndarray, pending: Any, explore: bool) -> Any: ...

    def reset(self) -> None: ...


class _PlanOnly:
    """A bare planner seen as a controller: ``decide`` is one plan, nothing else."""

    def __init__(self, planner: Any) -> None:
        self.planner = planner

    def decide(self, state: np.ndarray, pending: Any, explore: bool) -> Any:
        return self.planner.plan(state, pending)

    def reset(self) -> None:
        pass                          # a planner built for the measurement and dropped


def decision_times(controller: _Deciding, n: int, pending_steps: int, warmup: int = 10,
                   seed: int = 0, update: Callable[[], Any] | None = None) -> list[float]:
    """T_i (s) of ``n`` decisions without exploration, after ``warmup`` untimed ones.

    The one way T_i is measured (trainer, planner node, Table I): plan inputs from
    ``_states(n + warmup, seed)``, ``pending_steps`` zeros pending, ``update`` (e.g. one TD3
    step) timed with each decision when given. The controller is reset afterwards, so no
    warm start planned from a random state carries into the next decision.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1 \
            or not isinstance(warmup, int) or warmup < 0 \
            or not isinstance(pending_steps, int) or pending_steps < 0:
        raise InvalidInput(f"n = {n!r}, warmup = {warmup!r}, pending_steps = "
                           f"{pending_steps!r}: need integers n >= 1, warmup >= 0, "
                           "pending_steps >= 0")
    pending = np.zeros(pending_steps)
    times = []
    for i, state in enumerate(_states(n + warmup, seed)):
        start = time.perf_counter()
        controller.decide(state, pending, explore=False)
        if update is not None:
            update()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    controller.reset()
    return times


def table_row(times_s: Sequence[float], horizon: int, period_s: float,
              update_included: bool = False) -> dict[str, Any]:
    """One Table I row (T_i statistics, delay in periods, H_e,min) from measured T_i (s)."""
    if len(times_s) == 0:
        raise InvalidInput("times_s: empty, need at least one measured decision")
    stats = _summary_ms(times_s)
    return {"horizon": horizon, **stats,
            "delay": stats["mean_ms"] / 1e3 / period_s,
            "delay_p99": stats["p99_ms"] / 1e3 / period_s,
            "he_min": he_min(stats["p99_ms"] / 1e3, period_s),
            "he_min_mean": he_min(stats["mean_ms"] / 1e3, period_s),
            "update_included": update_included, "n": len(times_s)}


def measure_inference_time(planner: HybridPlanner | PlannerFactory,
                           horizons: Sequence[int] = (1, 3, 5, 10, 15), n: int = 200,
                           period_s: float = 0.02, pending_steps: int = 2,
                           warmup: int = 10, update: Callable[[], Any] | None = None,
                           seed: int = 0) -> list[dict[str, Any]]:
    """The paper's Table I for this planner: one row per H^p.

    ``planner`` is a HybridPlanner (re-built at each horizon with its model, agent and
    config) or a factory ``horizon -> HybridPlanner``. Each decision plans with
    ``pending_steps`` actions pending; ``update`` (e.g. one TD3 step) is timed with each
    decision when given, as the paper's T_i includes the online update.
    """
    if n < 1 or warmup < 0 or pending_steps < 0:
        raise InvalidInput(f"n = {n}, warmup = {warmup}, pending_steps = {pending_steps}: "
                           "need n >= 1, warmup >= 0, pending_steps >= 0")
    make = _factory(planner)
    rows = []
    for horizon in horizons:
        if not (isinstance(horizon, int) and horizon >= 1):
            raise InvalidInput(f"horizon = {horizon!r}: must be an integer >= 1")
        planner_h = make(horizon)
        planner_h.warmup(pending_steps)
        times = decision_times(_PlanOnly(planner_h), n, pending_steps, warmup, seed, update)
        rows.append(table_row(times, horizon, period_s, update is not None))
    return rows


def calibrated_delay(measure: Callable[[], dict[str, Any]], horizon: float, period_s: float,
                     margin: float = 1.0, attempts: int = 3, pause_s: float = 0.0,
                     horizon_name: str = "planner.horizon"
                     ) -> tuple[int, list[dict[str, Any]]]:
    """d = H_e,min(margin x T_i p99) from ``measure()`` (one Table I row), and the rows measured.

    A calibration takes few plans (tens), so one stall of the machine sets its p99 on its own.
    A d the plan horizon cannot cover is therefore measured again, ``pause_s`` later (other
    processes starting at the same time), up to ``attempts`` times, and the smallest d is
    kept; only if every attempt needs d > horizon is it refused, naming ``horizon_name``
    (the config field that holds the method's H^p).
    """
    if attempts < 1:
        raise InvalidInput(f"attempts = {attempts!r}: must be >= 1")
    rows: list[dict[str, Any]] = []
    best = None
    for attempt in range(attempts):
        if attempt:
            time.sleep(pause_s)
        row = measure()
        rows.append(row)
        d = he_min(margin * row["p99_ms"] / 1e3, period_s)
        best = d if best is None else min(best, d)
        if best <= horizon:
            return best, rows
    p99s = ", ".join(f"{row['p99_ms']:.1f}" for row in rows)
    raise ConfigError(f"{horizon_name} = {horizon}: below the calibrated d = {best} in all "
                      f"{attempts} calibrations (T_i p99 {p99s} ms): a plan could not cover "
                      "the time until the next one")


def format_table(rows: list[dict[str, Any]]) -> str:
    """Plain-text Table I (H^p, T_i mean +- std, p50, p99, delay, H_e,min)."""
    lines = ["H^p   T_i mean+-std (ms)   p50 (ms)   p99 (ms)   delay   H_e,min(p99)   "
             "H_e,min(mean)"]
    for r in rows:
        lines.append(f"{r['horizon']:>3}   {r['mean_ms']:8.2f} +- {r['std_ms']:5.2f}      "
                     f"{r['p50_ms']:8.2f}   {r['p99_ms']:8.2f}   {r['delay']:5.2f}   "
                     f"{r['he_min']:>12}   {r['he_min_mean']:>13}")
    return "\n".join(lines)


def _floor(agent: Any, feats: torch.Tensor, iterations: int, bfloat16: bool) -> None:
    """The bare network work of a plan: I x (actor + critic1 + critic2) on P states."""
    with torch.autocast("cpu", dtype=torch.bfloat16) if bfloat16 else contextlib.nullcontext():
        for _ in range(iterations):
            action = agent.actor(feats)
            agent.critic1(feats, action)
            agent.critic2(feats, action)


def bench_plan(cfg: PlannerConfig | None = None, *, task: TaskConfig | None = None,
               model_cfg: ModelConfig | None = None, td3_cfg: TD3Config | None = None,
               params: FurutaParams | None = None, n: int = 200, warmup: int = 20,
               pending_steps: int = 2, seed: int = 0) -> dict[str, Any]:
    """Planner latency vs its floor, measured interleaved in one run (JSON-able dict).

    ``ratio`` = planner p99 / floor p50, the target (<= 1.25 at the paper's
    settings); ``ratio_p50`` compares medians and ``ratio_p99`` tails (on a loaded machine
    the floor's own p99 / p50 can exceed 1.25). Networks and model carry untrained weights:
    the cost of a plan does not depend on their values.

    The ``cpu_*`` figures time the same calls on the thread's CPU clock, which does not run
    while the core is taken away (another process, or the hypervisor on a VM): where the
    wall-clock tail is long and the CPU-clock tail is not, the tail is the machine's, not
    the plan's. The deadline and the targets are wall clock.
    """
    from rthcp_core.agent.model import make_model
    from rthcp_core.agent.td3 import TD3Agent
    from rthcp_core.system import task as task_fn

    cfg = cfg or PlannerConfig()
    task = task or TaskConfig()
    if n < 1 or warmup < 0:
        raise ConfigError(f"bench_plan: n = {n}, warmup = {warmup}: need n >= 1, warmup >= 0")
    model = make_model(model_cfg or ModelConfig(), params or FurutaParams(), task, seed=seed)
    agent = TD3Agent(td3_cfg or TD3Config(), seed)
    previous_threads = torch.get_num_threads()
    compile_start = time.perf_counter()
    planner = HybridPlanner(model, agent, cfg, task, seed)
    planner.warmup(pending_steps)
    compile_s = time.perf_counter() - compile_start
    states = _states(n + warmup, seed)
    pending = np.zeros(pending_steps)
    bfloat16 = cfg.dtype == "bfloat16"
    torch.set_num_threads(cfg.threads)
    try:
        with torch.inference_mode():
            feats = task_fn.features(torch.as_tensor(states[:cfg.population],
                                                     dtype=torch.float32))
            if feats.shape[0] < cfg.population:
                feats = feats.repeat(math.ceil(cfg.population / feats.shape[0]), 1)
            feats = feats[:cfg.population].contiguous()
        # (wall, CPU) seconds per call: plan, floor
        timed: tuple[list[tuple[float, float]], ...] = ([], [])
        for i, state in enumerate(states):
            # alternate the order so neither side always runs on a warm cache
            for which in ((0, 1) if i % 2 == 0 else (1, 0)):
                start, cpu_start = time.perf_counter(), time.thread_time()
                if which == 0:
                    planner.plan(state, pending)
                else:
                    with torch.inference_mode():
                        _floor(agent, feats, cfg.iterations, bfloat16)
                if i >= warmup:
                    timed[which].append((time.perf_counter() - start,
                                         time.thread_time() - cpu_start))
    finally:
        torch.set_num_threads(previous_threads)
    (plan_stats, plan_cpu), (floor_stats, floor_cpu) = (
        (_summary_ms([wall for wall, _ in calls]), _summary_ms([cpu for _, cpu in calls]))
        for calls in timed)
    return {
        "p50_ms": plan_stats["p50_ms"], "p99_ms": plan_stats["p99_ms"],
        "mean_ms": plan_stats["mean_ms"], "std_ms": plan_stats["std_ms"],
        "max_ms": plan_stats["max_ms"],
        "floor_ms": floor_stats["p50_ms"], "floor_p99_ms": floor_stats["p99_ms"],
        "ratio": plan_stats["p99_ms"] / floor_stats["p50_ms"],
        "ratio_p50": plan_stats["p50_ms"] / floor_stats["p50_ms"],
        "ratio_p99": plan_stats["p99_ms"] / floor_stats["p99_ms"],   # tails vs tails
        "cpu_p50_ms": plan_cpu["p50_ms"], "cpu_p99_ms": plan_cpu["p99_ms"],
        "floor_cpu_ms": floor_cpu["p50_ms"], "floor_cpu_p99_ms": floor_cpu["p99_ms"],
        "cpu_ratio": plan_cpu["p99_ms"] / floor_cpu["p50_ms"],
        "dtype": cfg.dtype, "threads": cfg.threads, "population": cfg.population,
        "policy_samples": cfg.policy_samples, "iterations": cfg.iterations,
        "horizon": cfg.horizon, "elites": cfg.elites, "pending_steps": pending_steps,
        "hidden_sizes": list((td3_cfg or TD3Config()).hidden_sizes),
        # what ran: a compile that failed fell back to eager, which the figures then are
        "torch_compile": planner.compiled, "compile_error": planner.compile_error,
        "warmup_s": compile_s, "n": n,
        "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
    }
