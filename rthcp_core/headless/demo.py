"""`make demo-headless`: RT-HCP learns the swing-up on the simulated twin, then is evaluated.

Uses config/train.yaml (all unmodeled effects of the twin on). Leaves in the output
directory the learning curve, the evaluation trajectory, eval.csv, checkpoints and a
summary, and prints where they are.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from rthcp_core.config import RunConfig, load_config
from rthcp_core.headless.metrics import report_json

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "config" / "train.yaml"


def run_demo(output: Path, quick: bool = False) -> int:
    from rthcp_core.headless.trainer import evaluate, train
    config = load_config(DEFAULT_CONFIG) if DEFAULT_CONFIG.exists() else RunConfig()
    # RT-HCP passes return 300 at about 5k steps on the twin (BENCHMARKS.md): 7.5k steps
    # show the whole curve in a demo's time; `rthcp train` runs the full 20k budget.
    steps, every, episodes = (2000, 1000, 1) if quick else (7500, 2500, 5)
    config = dataclasses.replace(config, schedule=dataclasses.replace(
        config.schedule, total_steps=steps, eval_every=every, eval_episodes=episodes))
    print(f"rthcp demo: training {config.algorithm.upper()} for "
          f"{config.schedule.total_steps} steps on the twin (seed {config.seed}) -> {output}")
    summary = train(config, output, progress=True, resume=False)
    checkpoint = sorted((output / "checkpoints").glob("checkpoint_*.pt"))[-1]
    episodes = 2 if quick else config.schedule.final_eval_episodes
    report = evaluate(checkpoint, episodes, output / "evaluation")
    result = {"training": summary,
              "evaluation": {k: v for k, v in report.items() if k != "per_episode"}}
    (output / "demo_summary.json").write_text(report_json(result))
    print(report_json(result))
    print(f"\nlearning curve : {output / 'learning_curve.png'}")
    print(f"trajectory     : {output / 'evaluation' / 'trajectory.png'}")
    print(f"summary        : {output / 'demo_summary.json'}")
    return 0
