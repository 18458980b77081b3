"""Sample efficiency on the twin: RT-HCP vs TD3, steps to return 300, final control quality.

Full study (the target: 3 seeds, d = calibrated and d = 2, all unmodeled effects on):

    .venv/bin/python test/benchmarks/bench_learning.py --seeds 0 1 2 --delays 0 2

Each run is a separate `rthcp train` process with one torch thread; ``--jobs`` run
side by side. Prints the `rthcp compare` table of the runs and writes ``results.json`` and a
combined learning-curve PNG into ``--out``. Under pytest (``make bench``) a single seed of
each algorithm runs; set RTHCP_BENCH_SEEDS="0 1 2" for more.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from rthcp_core.headless import compare  # noqa: E402


def _delays(algorithm: str, delays: list[int]) -> list[int]:
    """TD3 always runs with d = 1: its act() takes well under a period (the paper's 0.8)."""
    return delays if algorithm == "rthcp" else [1]


def _run_dir(out: Path, algorithm: str, delay: int, seed: int) -> Path:
    return out / f"{algorithm}_d{delay}_s{seed}"


def _launch(algorithm: str, delay: int, seed: int, steps: int, out: Path,
            stop_return: float) -> subprocess.Popen:
    run_dir = _run_dir(out, algorithm, delay, seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "rthcp_core.headless.cli", "train", "--algorithm", algorithm,
           "--delay", str(delay), "--seed", str(seed), "--steps", str(steps),
           "--stop-return", str(stop_return), "--output", str(run_dir), "--quiet", "--fresh"]
    log = (run_dir / "train.log").open("w")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)


def run_study(seeds, delays, algorithms, steps, jobs, out: Path, eval_episodes: int,
              stop_return: float = 0.0) -> dict:
    """Runs every (algorithm, d, seed) that has no summary.json yet in ``out``, then reports."""
    out.mkdir(parents=True, exist_ok=True)
    queue = [(a, d, s) for a in algorithms for d in _delays(a, delays)
             for s in seeds if not (_run_dir(out, a, d, s) / "summary.json").exists()]
    running: list[tuple[tuple, subprocess.Popen, float]] = []
    t0 = time.perf_counter()
    while queue or running:
        while queue and len(running) < jobs:
            key = queue.pop(0)
            running.append((key, _launch(*key, steps, out, stop_return),
                            time.perf_counter()))
        time.sleep(2.0)
        for item in list(running):
            key, proc, started = item
            if proc.poll() is not None:
                running.remove(item)
                print(f"[{time.perf_counter() - t0:7.0f} s] finished {key} rc={proc.returncode}"
                      f" in {time.perf_counter() - started:.0f} s", flush=True)
    finished, failed = [], []
    for algorithm in algorithms:
        for delay in _delays(algorithm, delays):
            for seed in seeds:
                run_dir = _run_dir(out, algorithm, delay, seed)
                if not (run_dir / "summary.json").exists():
                    failed.append({"algorithm": algorithm, "delay_arg": delay, "seed": seed,
                                   "error": (run_dir / "train.log").read_text()[-2000:]})
                    continue
                run = compare.load_run(run_dir)
                # a run stopped at --stop-return has no final policy to judge
                if run.summary["steps"] >= steps:
                    (run,) = compare.evaluate_missing([run], eval_episodes)
                finished.append(run)
    result = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": _machine(),
              "steps": steps, "failed": failed}
    if finished:
        result.update(compare.compare(finished))
        compare.plot(finished, result, out / "learning_curves.png")
    (out / "results.json").write_text(json.dumps(result, indent=2, default=str))
    return result


def _machine() -> str:
    import platform
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def _print(result: dict) -> None:
    print(f"\nlearning benchmark ({result['date']}, {result['machine']}), "
          f"{result['steps']} steps per run")
    if "groups" in result:
        print(compare.format_table(result))
    for run in result["failed"]:
        print(f"FAILED {run['algorithm']} d={run['delay_arg']} seed {run['seed']}:\n"
              f"{run['error']}")


def test_learning_benchmark(tmp_path):
    seeds = [int(s) for s in os.environ.get("RTHCP_BENCH_SEEDS", "0").split()]
    steps = int(os.environ.get("RTHCP_BENCH_STEPS", "20000"))
    result = run_study(seeds, [0], ["rthcp", "td3"], steps, jobs=2, out=tmp_path,
                       eval_episodes=10)
    _print(result)
    assert not result["failed"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--delays", type=int, nargs="+", default=[0, 2],
                        help="RT-HCP d values; 0 = calibrated H_e,min (TD3 always d = 1)")
    parser.add_argument("--algorithms", nargs="+", default=["rthcp", "td3"])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--stop-return", type=float, default=0.0,
                        help="end runs once an evaluation reaches this (steps-to-300 only)")
    parser.add_argument("--out", default=str(ROOT / "runs" / "bench_learning"))
    args = parser.parse_args(argv)
    result = run_study(args.seeds, args.delays, args.algorithms, args.steps, args.jobs,
                       Path(args.out), args.eval_episodes, args.stop_return)
    _print(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
