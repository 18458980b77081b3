"""Decision time of the two model-based baselines, RT-PETS and RT-TDMPC, at their published
settings and at their CPU presets, side by side in one run, with the multiply-adds their
networks compute per decision (run: pytest -s this file).

One torch thread, fp32, eager; untrained networks (a decision's cost does not depend on the
weights, but for PETS's early stop of CEM once its variance falls below stop_variance).
d = 2 pending actions. The published settings decide
once per several seconds (PETS) or about a second (TD-MPC) on a 2-core CPU: fewer of them
are timed. RTHCP_BENCH_DECISIONS sets the count at the presets (default 100).
"""
from __future__ import annotations

import os
import time

import numpy as np
import torch

from rthcp_core.agent.controllers import make_controller
from rthcp_core.agent.methods import fresh_networks
from rthcp_core.agent.pets import decision_floor_flops as pets_flops
from rthcp_core.agent.tdmpc import decision_floor_flops as tdmpc_flops
from rthcp_core.config import PETSConfig, RunConfig, TDMPCConfig

PENDING = 2


def _decision_ms(config: RunConfig, n: int, warmup: int = 3) -> np.ndarray:
    torch.set_num_threads(1)
    controller = make_controller(config, *fresh_networks(config), training_step=lambda: 10**6)
    rng = np.random.default_rng(0)
    times = []
    for i in range(warmup + n):
        state = rng.uniform(-0.1, 0.1, 4)
        t0 = time.perf_counter()
        controller.decide(state, np.zeros(PENDING), explore=False, start_tick=i * PENDING)
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    return np.asarray(times)


def test_bench_baseline_decisions() -> None:
    n = int(os.environ.get("RTHCP_BENCH_DECISIONS", "100"))
    rows = []
    for algorithm, section, published, preset, flops, runs in (
            ("rtpets", "pets", PETSConfig(), PETSConfig.cpu_preset(), pets_flops, 3),
            ("rttdmpc", "tdmpc", TDMPCConfig(), TDMPCConfig.cpu_preset(), tdmpc_flops, 10)):
        for name, cfg, count in (("published", published, runs), ("cpu preset", preset, n)):
            config = RunConfig(algorithm=algorithm, delay_steps=PENDING, **{section: cfg})
            ms = _decision_ms(config, count)
            rows.append((algorithm, name, count, float(np.median(ms)),
                         float(np.percentile(ms, 99)), flops(cfg, PENDING) / 1e6))
    print("\nmethod   settings    decisions  p50 ms   p99 ms   Mmul-add/decision")
    for algorithm, name, count, p50, p99, mflop in rows:
        print(f"{algorithm:8s} {name:11s} {count:9d} {p50:8.1f} {p99:8.1f} {mflop:12.1f}")
    assert all(np.isfinite(row[3]) for row in rows)
