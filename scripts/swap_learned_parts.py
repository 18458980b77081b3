"""Which learned part holds a final policy's rotor offset: the model, or the actor-critic?

    .venv/bin/python test/benchmarks/swap_learned_parts.py RUN_A/checkpoints/X.pt \\
        RUN_B/checkpoints/Y.pt [--delay D] [--episodes 10]

Plans with A's model and B's actor and critics, then with B's model and A's networks (A's
config, d = D or A's trained d), and evaluates each as `rthcp evaluate` does (same seeds).
Prints per pairing the return, rotor mean |theta| after the swing-up, the upright fraction
and each episode's mean theta over its last 100 ticks: where the rotor rests. Both runs must
share network and model sizes.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rthcp_core.agent.schedule import Learner  # noqa: E402
from rthcp_core.config import RunConfig  # noqa: E402
from rthcp_core.headless.metrics import episode_metrics  # noqa: E402
from rthcp_core.headless.trainer import (EVALUATION_SEED, build_agent,  # noqa: E402
                                         evaluate_episodes, load_policy)


def _pairing(config: RunConfig, model_from: Learner, nets_from: Learner, episodes: int) -> dict:
    learner = Learner(config)
    learner.model.load_state_dict(model_from.model.state_dict())
    learner.agent.load_state_dict(nets_from.agent.state_dict())
    results = evaluate_episodes(config, build_agent(config, learner), episodes,
                                EVALUATION_SEED)
    metrics = [episode_metrics(r.states, config.task.period_s) for r in results]
    return {"return": round(float(np.mean([r.episode_return for r in results])), 1),
            "rotor_mean_rad": round(float(np.mean([m["rotor_deviation_mean_rad"]
                                                   for m in metrics])), 3),
            "upright": round(float(np.mean([m["upright_fraction"] for m in metrics])), 3),
            "theta_last_100_ticks_rad": [round(float(np.mean(r.states[-100:, 0])), 2)
                                         for r in results]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint_a")
    parser.add_argument("checkpoint_b")
    parser.add_argument("--delay", type=int, help="d to plan with (default: A's trained d)")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    for name in ("delay", "episodes"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name} {getattr(args, name)}: must be at least 1")
    config_a, learner_a = load_policy(args.checkpoint_a)
    _, learner_b = load_policy(args.checkpoint_b)
    if args.delay is not None:
        config_a = dataclasses.replace(config_a, delay_steps=args.delay)
    for name, model_from, nets_from in (("model A + networks B", learner_a, learner_b),
                                        ("model B + networks A", learner_b, learner_a)):
        print(name, json.dumps(_pairing(config_a, model_from, nets_from, args.episodes)),
              flush=True)


if __name__ == "__main__":
    main()
