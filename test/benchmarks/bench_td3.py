"""TD3 update speed: batch 256, 400-300 nets, 1 torch thread (run: pytest -s this file)."""
import time

import numpy as np
import torch

from rthcp_core.agent.replay import ReplayBuffer
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.config import TD3Config


def _filled_buffer(n: int, rng: np.random.Generator) -> ReplayBuffer:
    buffer = ReplayBuffer(n)
    states = rng.normal(size=(n, 4))
    buffer.add_batch(states, rng.uniform(-1, 1, n), rng.uniform(0, 1, n),
                     states + 0.01 * rng.normal(size=(n, 4)), rng.random(n) < 0.01,
                     np.arange(n) // 500)
    return buffer


def test_bench_td3_update() -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    cfg = TD3Config()
    agent = TD3Agent(cfg, seed=0)
    buffer = _filled_buffer(20000, rng)
    for _ in range(20):  # warm-up: allocator, Adam state
        agent.update(buffer.sample(cfg.batch_size, rng))

    n = 200
    batches = [buffer.sample(cfg.batch_size, rng) for _ in range(n)]
    start = time.perf_counter()
    for _ in range(n):
        buffer.sample(cfg.batch_size, rng)
    sample_ms = (time.perf_counter() - start) * 1e3 / n
    times = []
    for batch in batches:
        start = time.perf_counter()
        agent.update(batch)
        times.append(time.perf_counter() - start)
    ms = np.array(times) * 1e3
    state = torch.as_tensor(rng.normal(size=(1, 4)), dtype=torch.float32)
    start = time.perf_counter()
    for _ in range(n):
        agent.policy(state)
    act_ms = (time.perf_counter() - start) * 1e3 / n
    # every policy_delay-th update also steps the actor and the targets: report both kinds
    with_actor = ms[(np.arange(n) + 21) % cfg.policy_delay == 0]
    critic_only = ms[(np.arange(n) + 21) % cfg.policy_delay != 0]
    print(f"\nTD3 update (batch {cfg.batch_size}, {cfg.hidden_sizes}, 1 thread, {n} updates): "
          f"mean {ms.mean():.2f} ms, p90 {np.percentile(ms, 90):.2f} ms; median critic-only "
          f"{np.median(critic_only):.2f} ms, with actor+polyak {np.median(with_actor):.2f} ms; "
          f"replay sample {sample_ms:.3f} ms; policy(1 state) {act_ms:.3f} ms")
