"""Planner speed at the paper's settings (P=500, 50 from pi, I=3, H^p=5, 400-300 nets, one
thread): latency vs the floor 3 x (actor + critic1 + critic2) on 500 states, timed
interleaved in the same run; then the paper's Table I (T_i per H^p).

Run: pytest -s test/benchmarks/bench_planner.py. The target is p99 <= 12 ms and
p99 / floor <= 1.25 (``ratio``). Set RTHCP_BENCH_COMPILE=0 to skip the torch.compile runs
(each compiles for about a minute on a 2-core machine before it is timed).
"""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import torch

from rthcp_core.agent.model import make_model
from rthcp_core.agent.planner import HybridPlanner
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.config import FurutaParams, ModelConfig, PlannerConfig, TaskConfig, TD3Config
from rthcp_core.headless.calibrate import bench_plan, format_table, measure_inference_time

PAPER = PlannerConfig()                 # P=500, 50 from pi, I=3, H^p=5, fp32, 1 thread
COMPILE = os.environ.get("RTHCP_BENCH_COMPILE", "1") != "0"


def _show(label: str, out: dict) -> None:
    verdict = "meets" if out["p99_ms"] <= 12.0 and out["ratio"] <= 1.25 else "misses"
    print(f"\n[{label}] {verdict} the target (p99 <= 12 ms, p99/floor <= 1.25)")
    print(json.dumps(out, indent=1))


def test_bench_plan_eager() -> None:
    for dtype in ("float32", "bfloat16"):
        _show(f"eager {dtype}", bench_plan(dataclasses.replace(PAPER, dtype=dtype), n=200))


def test_bench_plan_compiled() -> None:
    if not COMPILE:
        print("\n[compiled] skipped (RTHCP_BENCH_COMPILE=0)")
        return
    for dtype in ("float32", "bfloat16"):
        _show(f"torch.compile {dtype}",
              bench_plan(dataclasses.replace(PAPER, dtype=dtype, torch_compile=True), n=200))


def test_compiled_plan_matches_eager_and_sees_in_place_updates() -> None:
    """The compiled kernel is the same function: same draws, same plan; and it must read
    the current weights (no frozen copies), since TD3 updates them in place every step."""
    if not COMPILE:
        return
    task = TaskConfig()
    model = make_model(ModelConfig(), FurutaParams(), task, seed=0)
    torch.nn.init.normal_(model.net[-1].weight, std=0.05,
                          generator=torch.Generator().manual_seed(1))
    agent = TD3Agent(TD3Config(), 0)
    eager = HybridPlanner(model, agent, PAPER, task, seed=3)
    compiled = HybridPlanner(model, agent, dataclasses.replace(PAPER, torch_compile=True),
                             task, seed=3)
    compiled.warmup(2)
    state, pending = np.array([0.2, 0.4, -1.0, 2.0]), np.array([0.3, -0.1])
    for round_ in range(2):
        a, b = eager.plan(state, pending), compiled.plan(state, pending)
        diff = float(np.abs(a.actions - b.actions).max())
        print(f"\n[compiled vs eager, round {round_}] max |da| = {diff:.2e}, "
              f"G {a.predicted_return:.4f} vs {b.predicted_return:.4f}")
        assert abs(a.predicted_return - b.predicted_return) < 1e-3 * max(
            1.0, abs(a.predicted_return))
        with torch.no_grad():                       # an in-place update, as TD3 makes
            for p in agent.actor.parameters():
                p.mul_(1.5)


def test_inference_time_table() -> None:
    task = TaskConfig()
    model = make_model(ModelConfig(), FurutaParams(), task, seed=0)
    planner = HybridPlanner(model, TD3Agent(TD3Config(), 0), PAPER, task, seed=0)
    rows = measure_inference_time(planner, horizons=(1, 3, 5, 10, 15), n=200,
                                  period_s=task.period_s, pending_steps=2)
    print("\n[Table I, eager fp32, 1 thread, plan only (no TD3 update), d = 2 pending]")
    print(format_table(rows))
