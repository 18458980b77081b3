"""Twin step cost, default and ideal twin, 10 substeps (run: pytest -s this file)."""
import time

import numpy as np

from rthcp_core.config import TwinConfig
from rthcp_core.system.twin import FurutaTwinEnv


def _step_us(twin: TwinConfig, n: int = 20000) -> float:
    env = FurutaTwinEnv(twin=twin)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (n, 1)).astype(np.float32)
    best = float("inf")
    for _ in range(3):   # best of three: the machine is shared
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        best = min(best, (time.perf_counter() - start) / n * 1e6)
    return best


def test_bench_twin_step() -> None:
    default_us, ideal_us = _step_us(TwinConfig()), _step_us(TwinConfig.ideal())
    print(f"\nFurutaTwinEnv.step (10 substeps, incl. resets): default twin {default_us:.1f} us, "
          f"ideal twin {ideal_us:.1f} us")
