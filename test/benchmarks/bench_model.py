"""Dynamics-model cost and accuracy, 1 torch thread (run: pytest -s this file).

Prints step() cost at the planner's batch (B = 500), the fit time on 10k twin transitions
(default ModelConfig), and the open-loop angle error of prior / hybrid / mlp on held-out
twin data at horizons 5, 10 and 25 steps (the paper's Fig. 7 evaluation).
"""
import time

import numpy as np
import torch

from rthcp_core.agent.model import episode_windows, fit_model, make_model, multistep_error
from rthcp_core.config import FurutaParams, ModelConfig, TaskConfig, TwinConfig
from rthcp_core.system.physics import mechanical_energy
from rthcp_core.system.twin import FurutaTwinEnv

TASK = TaskConfig()
PARAMS = FurutaParams()
HORIZONS = (1, 5, 10, 25)


def _twin_data(n: int, seed: int, swing_up: bool = False):
    """Default twin (all effects on) under smoothed random actions, AR(1) with rho 0.8, or
    (``swing_up``) a noisy energy-pumping controller that swings the pendulum through
    upright: states the random-action training data never reach."""
    env = FurutaTwinEnv(TASK, PARAMS, TwinConfig())
    rng = np.random.default_rng(seed)
    rows, episode = [], []
    obs, _ = env.reset(seed=seed)
    a, ep = 0.0, 0
    upright_j = PARAMS.pendulum_mass_kg * PARAMS.gravity_m_s2 * PARAMS.pendulum_length_m
    while len(rows) < n:
        if swing_up:
            pump = 500.0 * (1.3 * upright_j - mechanical_energy(obs, PARAMS)) \
                * np.sign(obs[3] * np.cos(obs[1]))
            a = float(np.clip(pump + 0.5 * obs[0] + 0.05 * obs[2] + 0.2 * rng.normal(), -1, 1))
        else:
            a = float(np.clip(0.8 * a + 0.36 * rng.normal(), -1.0, 1.0))
        nxt, _, terminated, truncated, _ = env.step(np.array([a], dtype=np.float32))
        rows.append((obs, a, nxt))
        episode.append(ep)
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
            a, ep = 0.0, ep + 1
    states, actions, next_states = (np.array(x) for x in zip(*rows))
    return states, actions, next_states, np.array(episode)


def _windows(data, horizon: int, every: int):
    return episode_windows(*data, horizon=horizon, every=every)


def _step_us(kind: str, batch: int = 500, calls: int = 1000) -> float:
    model = make_model(ModelConfig(kind=kind), PARAMS, TASK, seed=0)
    state = torch.randn(batch, 4)
    action = torch.rand(batch) * 2 - 1
    best = float("inf")
    with torch.inference_mode():
        for _ in range(100):
            model.step(state, action)
        for _ in range(3):   # best of three: the machine is shared
            start = time.perf_counter()
            for _ in range(calls):
                model.step(state, action)
            best = min(best, (time.perf_counter() - start) / calls)
    return best * 1e6


def test_bench_model() -> None:
    torch.set_num_threads(1)
    for kind in ("hybrid", "mlp"):
        print(f"\n{kind:6s} step(B=500): {_step_us(kind):7.1f} us")

    train = _twin_data(10000, seed=0)
    held_out = {
        "random actions (as trained)": _windows(_twin_data(4000, seed=1), max(HORIZONS), 10),
        "swing-ups through upright (unseen)": _windows(_twin_data(4000, seed=2, swing_up=True),
                                                       max(HORIZONS), 10)}
    models = {"prior": make_model(ModelConfig(kind="hybrid"), PARAMS, TASK, seed=0)}
    for kind in ("hybrid", "mlp"):
        cfg = ModelConfig(kind=kind)
        model = make_model(cfg, PARAMS, TASK, seed=0)
        fit_model(model, *train[:3], cfg, episode_id=train[3],   # warm-up (one-off costs)
                  generator=torch.Generator().manual_seed(0))
        model = make_model(cfg, PARAMS, TASK, seed=0)
        start = time.perf_counter()
        losses = fit_model(model, *train[:3], cfg, episode_id=train[3],
                           generator=torch.Generator().manual_seed(0))
        seconds = time.perf_counter() - start
        print(f"{kind:6s} fit 10k transitions: {seconds:5.2f} s, {losses['steps']} steps "
              f"({seconds / losses['steps'] * 1e3:.2f} ms/step, K={cfg.rollout_steps}), "
              f"pred loss {losses['pred_loss_first']:.3f} -> {losses['pred_loss_last']:.3f}")
        models[kind] = model

    for title, (truth, acts) in held_out.items():
        reach = np.abs(truth[..., 1]).max()
        print(f"held-out {title}: {len(truth)} windows, max |alpha| {reach:.2f} rad "
              f"(training {np.abs(train[0][:, 1]).max():.2f})")
        for label, components, unit in (("angles", (0, 1), "rad"), ("rates", (2, 3), "rad/s")):
            print(f"  open-loop RMS error, {label} ({unit}) " +
                  "  ".join(f"k={k:<4d}" for k in HORIZONS))
            for name, model in models.items():
                error = multistep_error(model, truth, acts, components=components)
                print(f"    {name:6s}{' ' * (len(label) + len(unit) + 18)}" +
                      "  ".join(f"{error[k - 1]:.4f}" for k in HORIZONS))
