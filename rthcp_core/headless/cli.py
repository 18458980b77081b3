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

from rthcp_core.config import ALGORITHMS, ConfigError, RunConfig, load_config
from rthcp_core.headless.metrics import report_json
from rthcp_core.validation import CheckpointError, InvalidInput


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


def _inspection_failed(command: str, exc: Exception) -> int:
    """A bad topic, type, field or bag: one line naming it, status 2 (no traceback)."""
    print(f"rthcp {command}: {' '.join(str(exc).split())}", file=sys.stderr)
    return 2


def _rclpy_missing(command: str, exc: ImportError) -> int:
    return _inspection_failed(command, RuntimeError(
        f"needs rclpy ({exc}); `make venv` installs it (requirements.txt)"))


def cmd_topic(args) -> int:
    """`rthcp topic list | echo | hz | info` (rthcp_ros.inspect_topics): rclpy is imported
    here, so the other commands never need it."""
    command = f"topic {args.verb}"
    try:
        from rthcp_ros import inspect_topics as topics
    except ImportError as exc:
        return _rclpy_missing(command, exc)
    try:
        if args.verb == "list":
            return topics.topic_list(domain_id=args.domain_id, show_types=args.show_types,
                                     count_only=args.count_topics,
                                     include_hidden=args.include_hidden_topics,
                                     verbose=args.verbose_list, spin_time_s=args.spin_time)
        if args.verb == "echo":
            return topics.topic_echo(args.topic_name, args.message_type,
                                     domain_id=args.domain_id, once=args.once,
                                     field=args.field,
                                     truncate_length=None if args.full_length
                                     else args.truncate_length, timeout_s=args.timeout)
        if args.verb == "hz":
            return topics.topic_hz(args.topic_name, domain_id=args.domain_id,
                                   window=args.window, timeout_s=args.timeout)
        return topics.topic_info(args.topic_name, domain_id=args.domain_id,
                                 verbose=args.verbose_info, timeout_s=args.timeout)
    except (topics.TopicError, InvalidInput) as exc:
        return _inspection_failed(command, exc)


def cmd_bag_info(args) -> int:
    from rthcp_core.storage.bag_info import bag_info, format_bag_info
    from rthcp_core.storage.bag_reader import BagError
    try:
        print(format_bag_info(bag_info(args.bag)))
    except BagError as exc:
        return _inspection_failed("bag info", exc)
    return 0


def cmd_bag_play(args) -> int:
    from rthcp_core.storage.bag_reader import BagError
    try:
        from rthcp_ros import bag_play
        from rthcp_ros.inspect_topics import TopicError
    except ImportError as exc:
        return _rclpy_missing("bag play", exc)
    try:
        return bag_play.play(args.bag, rate=args.rate, topics=args.topics, loop=args.loop,
                             start_offset_s=args.start_offset, domain_id=args.domain_id,
                             delay_s=args.delay, wait_for_subscribers=args.wait_for_subscribers)
    except (BagError, TopicError, InvalidInput) as exc:
        return _inspection_failed("bag play", exc)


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


def _domain(p: argparse.ArgumentParser) -> None:
    p.add_argument("--domain-id", type=int, metavar="N",
                   help="ROS domain (default: ROS_DOMAIN_ID, else 0)")


def _topic_timeout(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the topic to appear (0 = as long as it takes; "
                        "default 10)")


def _add_inspection_parsers(sub) -> None:
    """`rthcp topic ...` and `rthcp bag ...`: the ros2 topic / ros2 bag verbs experiments
    need, with their arguments, for an install without the ros2 command."""
    p = sub.add_parser("topic", help="list, echo, hz, info of a live graph's topics "
                                     "(like ros2 topic)")
    verbs = p.add_subparsers(dest="verb", required=True)
    v = verbs.add_parser("list", help="the topics (name [type] with -t)")
    v.add_argument("-t", "--show-types", action="store_true", help="each topic's type")
    v.add_argument("-c", "--count-topics", action="store_true", help="only their number")
    v.add_argument("-v", "--verbose", dest="verbose_list", action="store_true",
                   help="published and subscribed topics with their endpoint counts")
    v.add_argument("--include-hidden-topics", action="store_true",
                   help="also names with a part starting with _")
    v.add_argument("--spin-time", type=float, default=1.0, metavar="S",
                   help="seconds of discovery before listing (default 1)")
    _domain(v)
    v = verbs.add_parser("echo", help="print its messages as YAML, --- between them")
    v.add_argument("topic_name")
    v.add_argument("message_type", nargs="?",
                   help="e.g. sensor_msgs/msg/JointState (default: the graph's)")
    v.add_argument("--once", action="store_true", help="the first message only, then exit")
    v.add_argument("--field", metavar="FIELD",
                   help="only this field of each message, e.g. header.stamp")
    v.add_argument("-l", "--truncate-length", type=_count, default=128, metavar="N",
                   help="cut strings and arrays longer than N (default 128)")
    v.add_argument("-f", "--full-length", action="store_true", help="cut nothing")
    _topic_timeout(v)
    _domain(v)
    v = verbs.add_parser("hz", help="its receive rate, each second")
    v.add_argument("topic_name")
    v.add_argument("-w", "--window", type=_count, default=10000, metavar="N",
                   help="intervals the statistics cover (default 10000)")
    _topic_timeout(v)
    _domain(v)
    v = verbs.add_parser("info", help="its type, publishers and subscribers")
    v.add_argument("topic_name")
    v.add_argument("-v", "--verbose", dest="verbose_info", action="store_true",
                   help="each endpoint: node, GID, QoS")
    _topic_timeout(v)
    _domain(v)
    for v in verbs.choices.values():
        v.set_defaults(func=cmd_topic)

    p = sub.add_parser("bag", help="bag info and play (like ros2 bag)")
    verbs = p.add_subparsers(dest="verb", required=True)
    v = verbs.add_parser("info", help="what a bag holds (no ROS needed)")
    v.add_argument("bag", help="a bag directory, its metadata.yaml or an .mcap file")
    v.set_defaults(func=cmd_bag_info)
    v = verbs.add_parser("play", help="publish a bag's messages with their recorded timing "
                                      "and QoS")
    v.add_argument("bag", help="a bag directory or an .mcap file")
    v.add_argument("-r", "--rate", type=float, default=1.0,
                   help="speed factor (default 1: as recorded)")
    v.add_argument("--topics", nargs="+", metavar="T", help="only these topics")
    v.add_argument("-l", "--loop", action="store_true", help="start over until Ctrl-C")
    v.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                   help="skip the first S seconds of the bag")
    v.add_argument("-d", "--delay", type=float, default=0.0, metavar="S",
                   help="seconds to wait before the first message")
    v.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                   help="hold the first message until every played topic has N subscribers")
    _domain(v)
    v.set_defaults(func=cmd_bag_play)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rthcp", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="learn the swing-up on the twin")
    _common(p)
    p.add_argument("--algorithm", choices=list(ALGORITHMS))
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
    _add_inspection_parsers(sub)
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
