"""`rthcp`: train, evaluate, compare, calibrate and benchmark RT-HCP on the simulated twin.

Every flag overrides one RunConfig field; everything else comes from the YAML given with
--config (see config/train.yaml) or the dataclass defaults, and the resolved config is
written next to the results so a run can be reproduced from its output directory.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

from rthcp_core.config import ConfigError, RunConfig, load_config
from rthcp_core.headless.metrics import report_json
from rthcp_core.storage.checkpoint import CheckpointError
from rthcp_core.validation import InvalidInput


def _run_config(args) -> RunConfig:
    config = load_config(args.config) if args.config else RunConfig()
    overrides = {}
    if getattr(args, "algorithm", None):
        overrides["algorithm"] = args.algorithm
    if getattr(args, "seed", None) is not None:
        overrides["seed"] = args.seed
    if getattr(args, "delay", None) is not None:
        overrides["delay_steps"] = args.delay
    if getattr(args, "jitter", False):
        overrides["inference_jitter"] = True
    config = dataclasses.replace(config, **overrides)
    schedule = {}
    if getattr(args, "steps", None) is not None:
        schedule["total_steps"] = args.steps
    if getattr(args, "stop_return", None) is not None:
        schedule["stop_return"] = args.stop_return
    if schedule:
        config = dataclasses.replace(config,
                                     schedule=dataclasses.replace(config.schedule, **schedule))
    return config


def cmd_train(args) -> int:
    from rthcp_core.headless.trainer import train
    config = _run_config(args)
    out = Path(args.output or f"runs/{config.algorithm}_seed{config.seed}")
    summary = train(config, out, progress=not args.quiet, resume=not args.fresh)
    print(report_json(summary))
    print(f"results in {out}/ (eval.csv, learning_curve.png, checkpoints/, summary.json)")
    return 0


def cmd_evaluate(args) -> int:
    from rthcp_core.headless.trainer import evaluate
    run_dir = Path(args.checkpoint).parent.parent
    # an evaluation under another d goes beside the run's own, which `compare` reads
    default = "evaluation" if args.delay is None else f"evaluation_d{args.delay}"
    out = Path(args.output or run_dir / default)
    report = evaluate(args.checkpoint, args.episodes, out, delay_steps=args.delay,
                      worker=False if args.in_process else None)
    print(report_json({k: v for k, v in report.items() if k != "per_episode"}))
    print(f"trajectory plot: {out / 'trajectory.png'}")
    return 0


def cmd_compare(args) -> int:
    from rthcp_core.headless import compare
    runs = [compare.load_run(path) for path in args.runs]
    if args.evaluate:
        runs = compare.evaluate_missing(runs, args.evaluate)
    result = compare.compare(runs, args.threshold)
    print(compare.format_table(result))
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(report_json(result))
    compare.plot(runs, result, out / "learning_curves.png")
    print(f"written: {out / 'compare.json'}, {out / 'learning_curves.png'}")
    return 0


def cmd_calibrate(args) -> int:
    from rthcp_core.headless.calibrate import format_table, measure_inference_time
    from rthcp_core.headless.trainer import build_agent
    config = dataclasses.replace(_run_config(args), delay_steps=1)
    if config.algorithm != "rthcp":
        raise ConfigError(f"RunConfig.algorithm = {config.algorithm!r}: calibrate times the "
                          "RT-HCP planner; the TD3 baseline has none (one actor call per "
                          "tick, d = 1)")
    planner = build_agent(config).planner
    rows = []
    for horizon in args.horizons:   # one at a time: a first compile takes minutes, say so
        print(f"H^p = {horizon}: compiling the planner (cached after the first time), then "
              f"timing {args.n} plans", file=sys.stderr, flush=True)
        rows += measure_inference_time(planner, horizons=(horizon,), n=args.n,
                                       period_s=config.task.period_s)
        print(f"H^p = {horizon}: T_i p99 {rows[-1]['p99_ms']:.1f} ms", file=sys.stderr,
              flush=True)
    print(format_table(rows))
    print(f"(dt = {config.task.period_s * 1e3:.0f} ms; H_e,min = int(T_i / dt) + 1 from p99)")
    return 0


def cmd_bench_plan(args) -> int:
    from rthcp_core.headless.calibrate import bench_plan
    config = _run_config(args)
    if args.dtype:
        config = dataclasses.replace(
            config, planner=dataclasses.replace(config.planner, dtype=args.dtype))
    result = bench_plan(config.planner, task=config.task, model_cfg=config.model,
                        td3_cfg=config.td3, params=config.physics, n=args.n,
                        seed=config.seed)
    print(json.dumps(result, indent=2))
    return 0


def cmd_demo(args) -> int:
    from rthcp_core.headless.demo import run_demo
    return run_demo(Path(args.output), quick=args.quick)


def cmd_emulator(args) -> int:
    from rthcp_core.hardware.emulator import run_emulator
    return run_emulator(args) or 0


def _count(text: str) -> int:
    """An argparse type: an integer of at least 1 (episodes, plans, horizons)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: must be at least 1")
    return value


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="YAML RunConfig (config/train.yaml); flags override it")
    p.add_argument("--seed", type=int, help="RunConfig.seed (default: the config's, 0)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rthcp", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="learn the swing-up on the twin")
    _common(p)
    p.add_argument("--algorithm", choices=["rthcp", "td3"])
    p.add_argument("--steps", type=int, help="environment steps (schedule.total_steps)")
    p.add_argument("--delay", type=int, help="d = H_e; 0 = calibrate from measured T_i")
    p.add_argument("--jitter", action="store_true",
                   help="draw each inference time from the measured distribution")
    p.add_argument("--stop-return", type=float,
                   help="stop once an evaluation reaches this mean return (0 = never)")
    p.add_argument("--output", help="output directory (default runs/<algorithm>_seed<seed>)")
    p.add_argument("--fresh", action="store_true",
                   help="start over: the run in --output moves to --output/previous")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a checkpoint (Table II, Fig. 5)")
    p.add_argument("checkpoint",
                   help="a checkpoint file, e.g. <run>/checkpoints/checkpoint_<step>.pt")
    p.add_argument("--episodes", type=_count, default=10,
                   help="evaluation episodes, without exploration noise (default 10)")
    p.add_argument("--delay", type=_count, metavar="D",
                   help="run the policy under d = D instead of the d it trained with "
                        "(output then defaults to <run>/evaluation_d<D>)")
    p.add_argument("--output", help="output directory (default <run>/evaluation)")
    p.add_argument("--in-process", action="store_true",
                   help="play every episode in this process (by default, with 2 CPUs or "
                        "more, a second process plays half of them: same episodes, faster)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("compare", help="runs side by side: steps to 300, final policies",
                       description="Groups `rthcp train` runs whose configs differ only in "
                       "the seed and reports per group the median steps to the success "
                       "return and each seed's final policy (Table II figures from "
                       "<run>/evaluation/, as `rthcp evaluate` leaves them).")
    p.add_argument("runs", nargs="+", help="run directories (the --output of rthcp train)")
    p.add_argument("--evaluate", type=_count, metavar="EPISODES",
                   help="evaluate each run's newest checkpoint over EPISODES episodes where "
                   "its evaluation is missing or older")
    p.add_argument("--threshold", type=float,
                   help="the return to count steps to (default: each run's "
                   "task.success_return, 300)")
    p.add_argument("--output", default="runs/compare",
                   help="where compare.json and learning_curves.png go (default runs/compare)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("calibrate", help="measure T_i per planning horizon (Table I)",
                       description="Times the planner at each horizon; with "
                       "planner.torch_compile (the default) it compiles one planner per "
                       "horizon first (minutes the first time, cached after); "
                       "the table is printed at the end.")
    _common(p)
    p.add_argument("--horizons", type=_count, nargs="+", default=[1, 3, 5, 10, 15],
                   help="planning horizons H^p to time (default 1 3 5 10 15)")
    p.add_argument("--n", type=_count, default=200, help="plans timed per horizon")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("bench", help="benchmarks")
    bench = p.add_subparsers(dest="bench", required=True)
    b = bench.add_parser("plan", help="planner latency vs the bare network floor (JSON)")
    _common(b)
    b.add_argument("--n", type=_count, default=300, help="plans timed (default 300)")
    b.add_argument("--dtype", choices=["float32", "bfloat16"],
                   help="planner.dtype (default: the config's, float32)")
    b.set_defaults(func=cmd_bench_plan)

    p = sub.add_parser("demo", help="train, evaluate and plot on the twin (make demo-headless)")
    # not runs/demo: that is the live demo's (make demo) bags and checkpoints, which a fresh
    # headless run would move to previous/ and so end the live demo's resume
    p.add_argument("--output", default="runs/demo_headless",
                   help="output directory (default runs/demo_headless)")
    p.add_argument("--quick", action="store_true", help="a short smoke run")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("firmware-emulator", help="the Furuta firmware over a pseudo-terminal")
    try:
        from rthcp_core.hardware.emulator import add_emulator_arguments
        add_emulator_arguments(p)
    except ImportError:  # pragma: no cover - emulator module missing
        pass
    p.set_defaults(func=cmd_emulator)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rthcp: invalid configuration: {exc}", file=sys.stderr)
        return 2
    except CheckpointError as exc:      # missing, corrupt or foreign checkpoint file
        print(f"rthcp: unusable checkpoint: {exc}", file=sys.stderr)
        return 2
    except InvalidInput as exc:         # a checkpoint's payload or data that does not fit
        print(f"rthcp: invalid input: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rthcp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:             # `rthcp compare ... | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no flush error
        return 141


if __name__ == "__main__":
    sys.exit(main())
