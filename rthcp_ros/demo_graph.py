"""`make demo`: the whole live graph on the twin, one process per node, learning.

    python -m rthcp_ros.demo_graph [--output DIR] [--minutes M] [--domain-id N]

Starts recorder, learner, executor, planner and bridge (``backend: sim``) as separate
processes (``python -m rthcp_ros.<node>_node --ros-args --params-file config/<node>.yaml``)
in a ROS_DOMAIN_ID of their own, with their output in ``DIR/logs/<node>.log``. A small node
in this process watches /diagnostics and /rthcp/episode and prints one progress line a
second. After ``--minutes`` of control, or on Ctrl-C / SIGTERM, it stops the nodes with
SIGINT in an order that keeps the run clean: the bridge first (it commands 0 V and stops
ticking, so nothing downstream sees a gap), then executor and planner, then the recorder
(it closes its bag), and the learner last (it writes its final checkpoint). It then draws
the learning curve from the learner's episodes.csv and writes ``DIR/summary.json``.

The nodes start and stop through ``rthcp_ros.launcher``: they run in their own session, so
a terminal Ctrl-C reaches only this process and the shutdown order holds; if this process
dies, the kernel sends them SIGTERM. The watching node is the launcher's Probe.

Running it again on the same DIR continues learning: the learner resumes from the bags and
its newest checkpoint there, and the planner starts from that checkpoint.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import random
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Iterable, Mapping

from rthcp_core.config import ALGORITHMS
from rthcp_core.graph.diagnostics import parse_status
from rthcp_ros import launcher
from rthcp_ros.launcher import REPO, summary_from_log, validate_domain_id

#: the run configs that let the model-based baselines decide within about a tick on a CPU
CPU_PRESETS = {"rtpets": "config/rtpets_cpu.yaml", "rttdmpc": "config/rttdmpc_cpu.yaml"}

NODES = ("recorder", "learner", "executor", "planner", "bridge")   # start order
STOP_ORDER = ("bridge", "executor", "planner", "recorder", "learner")
STOP_TIMEOUT_S = {"bridge": 20.0, "executor": 20.0, "planner": 20.0, "recorder": 30.0,
                  "learner": 120.0}   # the learner finishes its update, then checkpoints
STARTUP_TIMEOUT_S = 300.0   # imports, calibration and DDS discovery on a loaded machine
DOMAIN_RANGE = (100, 200)


# ---------------------------------------------------------------------------- pure parts

def _number(value: Any) -> float | None:
    """A finite float, or None for missing, non-numeric and NaN values."""
    if isinstance(value, bool) or value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _fmt(value: Any, spec: str = ".0f", missing: str = "-") -> str:
    number = _number(value)
    return missing if number is None else format(number, spec)


@dataclass
class LiveState:
    """What the progress line shows, fed by /diagnostics and /rthcp/episode (no ROS here)."""

    diagnostics: dict[str, dict[str, Any]] = field(default_factory=dict)
    kinds: dict[int, str] = field(default_factory=dict)      # episode -> "train" | "eval"
    last_return: dict[str, float] = field(default_factory=dict)
    best_eval_return: float | None = None
    returns_seen: int = 0
    started: bool = False                                     # an episode has started
    _last_ended: int = -1

    def on_status(self, name: str, pairs: Iterable[tuple[str, str]]) -> None:
        """One DiagnosticStatus as its name and (key, text) pairs."""
        self.on_values(*parse_status(name, pairs))

    def on_values(self, node: str, values: dict[str, Any]) -> None:
        """One node's parsed /diagnostics values (the launcher's Probe hands them so)."""
        self.diagnostics[node] = values
        if node == "bridge":
            self._bridge_return(values)

    def on_episode(self, text: str) -> None:
        from rthcp_core.messages import EpisodeEvent, InvalidInput
        try:
            record = EpisodeEvent.from_json(text)
        except InvalidInput:        # the nodes log it; the summary just does not count it
            return
        self.kinds[record.episode] = "eval" if record.evaluation else "train"
        if record.event == "start":
            self.started = True

    def _bridge_return(self, values: Mapping[str, Any]) -> None:
        """The bridge's ``last_return`` belongs to episode ``episode - 1``, the last ended."""
        episode, value = _number(values.get("episode")), _number(values.get("last_return"))
        if episode is None or value is None or int(episode) - 1 <= self._last_ended:
            return
        ended = int(episode) - 1
        self._last_ended = ended
        kind = self.kinds.get(ended, "train")
        self.last_return[kind] = value
        self.returns_seen += 1
        if kind == "eval" and (self.best_eval_return is None or value > self.best_eval_return):
            self.best_eval_return = value

    def value(self, node: str, key: str) -> Any:
        return self.diagnostics.get(node, {}).get(key)


def _updates(td3: Any, tdmpc: Any) -> Any:
    """The learner's gradient updates whichever method it runs (None before it reports)."""
    counts = [_number(x) for x in (td3, tdmpc) if _number(x) is not None]
    return sum(counts) if counts else None


def format_elapsed(seconds: float) -> str:
    seconds = max(0, int(seconds))
    return f"{seconds // 60:2d}:{seconds % 60:02d}"


def progress_line(elapsed_s: float, live: LiveState, width: int | None = None) -> str:
    """One status line: time, episode, returns, T_i p99 and d, gaps, learner progress, and
    the checkpoint version the learner announced vs the one the planner plans with (-1:
    none yet; a resumed learner announces again after its first new update)."""
    v = live.value
    line = (f"[{format_elapsed(elapsed_s)}] episode {_fmt(v('bridge', 'episode'))}"
            f" | return train {_fmt(live.last_return.get('train'), '.1f')}"
            f" eval {_fmt(live.last_return.get('eval'), '.1f')}"
            f" | T_i p99 {_fmt(v('planner', 't_i_ms_p99'), '.1f')} ms"
            f" d {_fmt(v('planner', 'd'))}"
            f" | gaps {_fmt(v('executor', 'gaps'))}"
            f" | learner {_fmt(v('learner', 'real_transitions'))} tr"
            f" {_fmt(_updates(v('learner', 'td3_updates'), v('learner', 'tdmpc_updates')))}"
            f" upd"
            f" ckpt v{_fmt(v('learner', 'checkpoint_version'), '.0f', '?')}"
            f" (planning v{_fmt(v('planner', 'checkpoint_version'), '.0f', '?')})")
    if width is not None and len(line) > width:
        line = line[:max(0, width - 1)] + "~"
    return line


def read_episode_rows(path: Path) -> list[dict[str, Any]]:
    """The learner's episodes.csv (one row per learned episode); [] if there is none yet."""
    if not path.exists():
        return []
    rows = []
    with path.open(newline="") as fh:
        for raw in csv.DictReader(fh):
            try:
                rows.append({"episode": int(raw["episode"]),
                             "evaluation": bool(int(raw["evaluation"])),
                             "terminated": bool(int(raw["terminated"])),
                             "return": float(raw["return"]), "step": int(raw["step"]),
                             "version": int(raw["version"])})
            except (KeyError, TypeError, ValueError):
                continue   # a row cut by a crash
    return rows


def summarize(final: Mapping[str, Mapping[str, Any]], rows: list[dict[str, Any]],
              live: LiveState, rows_before: int = 0) -> dict[str, Any]:
    """The run's figures: node counters (their SUMMARY lines, else the last /diagnostics),
    the returns seen live from the bridge, and the learner's episodes.csv."""
    def get(node: str, key: str) -> Any:
        value = final.get(node, {}).get(key)
        return live.value(node, key) if value is None else value

    ours = rows[rows_before:]
    evals = [r["return"] for r in ours if r["evaluation"]]
    trains = [r["return"] for r in ours if not r["evaluation"]]
    all_evals = [r["return"] for r in rows if r["evaluation"]]
    return {
        "ticks": get("bridge", "ticks"),
        "episodes": get("bridge", "episodes_done"),
        "return_train_last": live.last_return.get("train"),
        "return_eval_last": live.last_return.get("eval"),
        "return_eval_best": live.best_eval_return,
        "gaps": get("executor", "gaps"),
        "max_consecutive_gaps": get("executor", "max_consecutive_gaps"),
        "plans_late": get("executor", "plans_late"),
        "plan_latency_ms_p99": get("executor", "plan_latency_ms_p99"),
        "d": get("planner", "d"),
        "t_i_ms_p50": get("planner", "t_i_ms_p50"),
        "t_i_ms_p99": get("planner", "t_i_ms_p99"),
        "late_decisions": get("planner", "late_decisions"),
        "planner_swaps": get("planner", "swaps"),
        "jitter_ms_p99": get("bridge", "jitter_ms_p99"),
        "safety_tripped": get("bridge", "safety_tripped"),
        "learner": {
            "episodes_learned": len(ours),
            "episodes_learned_total": len(rows),
            "eval_return_last": evals[-1] if evals else None,
            "eval_return_best": max(evals) if evals else None,
            "eval_return_best_total": max(all_evals) if all_evals else None,
            "train_return_last": trains[-1] if trains else None,
            "real_transitions": get("learner", "real_transitions"),
            "td3_updates": get("learner", "td3_updates"),
            "tdmpc_updates": get("learner", "tdmpc_updates"),
            "model_fits": get("learner", "model_fits"),
            "checkpoint_version": get("learner", "checkpoint_version"),
            "splits_behind": get("learner", "splits_behind"),
            "splits_behind_max": get("learner", "splits_behind_max"),
        },
        "recorder": {"written": get("recorder", "written"),
                     "dropped": get("recorder", "dropped"),
                     "closed_splits": get("recorder", "closed_splits")},
    }


def summary_text(summary: Mapping[str, Any]) -> str:
    lr = summary["learner"]
    return "\n".join([
        f"ticks {_fmt(summary['ticks'])}, episodes {_fmt(summary['episodes'])} "
        f"(learned {lr['episodes_learned']}; {lr['episodes_learned_total']} in episodes.csv)",
        f"return: last train {_fmt(summary['return_train_last'], '.1f')}, last eval "
        f"{_fmt(summary['return_eval_last'], '.1f')}, best eval "
        f"{_fmt(summary['return_eval_best'], '.1f')} (live); learner best eval "
        f"{_fmt(lr['eval_return_best'], '.1f')}",
        f"gaps {_fmt(summary['gaps'])} (max run {_fmt(summary['max_consecutive_gaps'])}), "
        f"T_i p50/p99 {_fmt(summary['t_i_ms_p50'], '.1f')}/"
        f"{_fmt(summary['t_i_ms_p99'], '.1f')} ms, d {_fmt(summary['d'])}, plan latency "
        f"p99 {_fmt(summary['plan_latency_ms_p99'], '.1f')} ms, bridge jitter p99 "
        f"{_fmt(summary['jitter_ms_p99'], '.2f')} ms",
        f"learner: {_fmt(lr['real_transitions'])} transitions, {_fmt(lr['td3_updates'])} "
        f"TD3 updates, {_fmt(lr.get('tdmpc_updates'))} TD-MPC updates, "
        f"{_fmt(lr['model_fits'])} model fits, checkpoint version "
        f"{_fmt(lr['checkpoint_version'])}, {_fmt(lr['splits_behind'])} splits not yet "
        f"learned at the stop (at most {_fmt(lr['splits_behind_max'])}); recorder wrote "
        f"{_fmt(summary['recorder']['written'])} messages, dropped "
        f"{_fmt(summary['recorder']['dropped'])}"])


def plot_learning_curve(rows: list[dict[str, Any]], path: Path, threshold: float = 300.0
                        ) -> Path:
    """Return of every learned episode vs the learner's real transitions at that point.

    Not rthcp_core.headless.plots.learning_curve: that one plots evaluation means with their spread,
    while the live graph has one return per episode, training and evaluation ones.
    """
    from rthcp_core.headless.plots import plt, save_returns_plot

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for evaluation, label, style in ((False, "training episodes", "."),
                                     (True, "evaluation episodes (no noise)", "o-")):
        points = [(r["step"], r["return"]) for r in rows if r["evaluation"] == evaluation]
        if points:
            steps, returns = zip(*points)
            ax.plot(steps, returns, style, label=label, alpha=0.6 if not evaluation else 1.0)
    if not rows:
        ax.text(0.5, 0.5, "no episode learned yet", transform=ax.transAxes, ha="center")
    ax.set_title("rthcp live graph on the twin", fontsize=10)
    return save_returns_plot(fig, ax, path, threshold, "real transitions learned (50 Hz ticks)",
                             "episode return", legend_loc="upper left")


# ---------------------------------------------------------------------------- processes

def pick_domain_id(rng: random.Random) -> int:
    """A random domain in DOMAIN_RANGE that no participant on this machine uses yet."""
    low, high = DOMAIN_RANGE
    return launcher.pick_domain_id(iter(lambda: rng.randint(low, high), None))


def node_params(output: Path, bag_name: str, planner_checkpoint: Path | None,
                run_config: Path | None = None, algorithm: str | None = None
                ) -> dict[str, list[str]]:
    """Per-node ``-p`` overrides: every path under ``output``, the RunConfig YAML the
    nodes that take one share (all but the recorder), and the planner's and learner's
    ``algorithm`` (their parameter files name one, which a run_config does not override)."""
    bags, checkpoints = output / "bags", output / "checkpoints"
    params = {
        "recorder": [f"output:={bags}", f"bag_name:={bag_name}"],
        "learner": [f"bag_dir:={bags}", f"checkpoint_dir:={checkpoints}"],
        "executor": [],
        "planner": [],
        # executor, planner and recorder subscribe to the joint states
        "bridge": ["backend:=sim", "wait_for_subscribers:=3"],
    }
    if planner_checkpoint is not None:
        params["planner"].append(f"checkpoint:={planner_checkpoint}")
    if run_config is not None:
        for node in ("bridge", "executor", "planner", "learner"):
            params[node].append(f"run_config:={run_config.resolve()}")
    if algorithm is not None:
        for node in ("planner", "learner"):
            params[node].append(f"algorithm:={algorithm}")
    return params


# ---------------------------------------------------------------------------- the demo

class _Progress:
    """One terminal line rewritten with \\r; without a terminal, a full line every 10 s."""

    def __init__(self) -> None:
        self.tty = sys.stdout.isatty()
        self._last_print = -math.inf
        self._shown = False

    def show(self, line_for_width) -> None:
        if self.tty:
            width = shutil.get_terminal_size((120, 24)).columns - 1
            sys.stdout.write("\r" + line_for_width(width).ljust(width))
            sys.stdout.flush()
            self._shown = True
        elif time.monotonic() - self._last_print >= 10.0:
            self._last_print = time.monotonic()
            print(line_for_width(None), flush=True)

    def say(self, text: str) -> None:
        if self._shown:
            sys.stdout.write("\n")
            self._shown = False
        print(text, flush=True)


def _line(monitor: launcher.Probe, live: LiveState, elapsed_s: float, width: int | None
          ) -> str:
    """The progress line, read under the monitor's lock: its thread feeds ``live``."""
    with monitor.lock:
        return progress_line(elapsed_s, live, width)


def run_demo(output: Path, minutes: float, domain_id: int, run_config: Path | None = None,
             algorithm: str | None = None) -> int:
    output = output.resolve()
    log_dir = output / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    checkpoints = output / "checkpoints"
    episodes_csv = checkpoints / "episodes.csv"
    rows_before = len(read_episode_rows(episodes_csv))
    from rthcp_core.storage.checkpoint import list_checkpoints
    found = list_checkpoints(checkpoints)
    planner_checkpoint = found[-1][1] if found else None
    bag_name = datetime.now().strftime("rthcp_%Y%m%d_%H%M%S")
    bag_path = output / "bags" / bag_name

    stop = threading.Event()
    reason = {"why": f"{minutes:g} min done"}

    def on_signal(signum, frame) -> None:
        if not stop.is_set():
            reason["why"] = signal.Signals(signum).name
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    launcher.use_local_discovery()
    env = launcher.node_env(domain_id)
    progress = _Progress()
    progress.say(f"rthcp demo: bridge (twin), executor, planner, recorder, learner in "
                 f"ROS_DOMAIN_ID={domain_id} for {minutes:g} min -> {output}")
    if planner_checkpoint is not None:
        progress.say(f"resuming: learner from {checkpoints}, planner from "
                     f"{planner_checkpoint.name} (delete {output} to start over)")
    progress.say(f"logs in {log_dir}; Ctrl-C stops the graph cleanly")

    live = LiveState()
    procs: dict[str, launcher.NodeProcess] = {}
    monitor: launcher.Probe | None = None
    failed: str | None = None
    t_launch = time.monotonic()
    t_control: float | None = None
    try:
        params = node_params(output, bag_name, planner_checkpoint, run_config, algorithm)
        for node in NODES:   # before the monitor's threads exist: fork stays simple
            procs[node] = launcher.start_node(node, params[node], log_dir / f"{node}.log",
                                              env)
        # /rthcp/episode is latched: nothing missed. Not the joint states: the bridge
        # starts once its 3 subscribers (executor, planner, recorder) are there
        monitor = launcher.Probe(domain_id, name="demo_graph_monitor",
                                 watch=("diagnostics", "episode"), on_status=live.on_values,
                                 on_episode=live.on_episode)
        deadline_s = minutes * 60.0
        while not stop.is_set():
            dead = [p for p in procs.values() if not p.running()]
            if dead:
                failed = dead[0].name
                reason["why"] = f"{failed} exited with {dead[0].returncode}"
                break
            now = time.monotonic()
            if t_control is None:
                if live.started or (_number(live.value("bridge", "ticks")) or 0) > 0:
                    t_control = now
                    progress.say(f"graph up after {now - t_launch:.1f} s; learning")
                elif now - t_launch > STARTUP_TIMEOUT_S:
                    failed = "startup"
                    reason["why"] = f"no episode started within {STARTUP_TIMEOUT_S:.0f} s"
                    break
            else:
                if now - t_control >= deadline_s:
                    break
                progress.show(lambda w: _line(monitor, live, now - t_control, w))
            stop.wait(1.0)
    finally:
        control_s = 0.0 if t_control is None else time.monotonic() - t_control
        progress.say(f"stopping ({reason['why']}): " + " -> ".join(STOP_ORDER))
        # a second Ctrl-C must not cut the shutdown short (the bag must close)
        for s in previous:
            signal.signal(s, lambda *_: progress.say("still stopping, please wait"))
        exit_codes: dict[str, int | None] = {}
        for node in STOP_ORDER:
            if node in procs:
                exit_codes[node] = procs[node].stop(STOP_TIMEOUT_S[node])
        if monitor is not None:
            monitor.close()

    final = {name: summary_from_log(proc.log()) or {} for name, proc in procs.items()}
    rows = read_episode_rows(episodes_csv)
    png = plot_learning_curve(rows, output / "learning_curve.png")
    summary = summarize(final, rows, live, rows_before)
    bad = {name: proc.returncode for name, proc in procs.items()
           if proc.killed or proc.returncode != 0 or not final.get(name)}
    for name in bad:
        tail = procs[name].log()[-1500:]
        progress.say(f"--- {name} (exit {procs[name].returncode}"
                     f"{', killed after timeout' if procs[name].killed else ''}) ---\n{tail}")
    summary.update({
        "domain_id": domain_id, "minutes": minutes, "stopped_by": reason["why"],
        "startup_s": None if t_control is None else round(t_control - t_launch, 1),
        "control_s": round(control_s, 1), "bag": str(bag_path), "learning_curve": str(png),
        "episodes_csv": str(episodes_csv), "logs": str(log_dir),
        "exit_codes": exit_codes, "nodes_failed": sorted(bad),
        "resumed_from": str(planner_checkpoint) if planner_checkpoint else None})
    summary_path = output / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2, default=str))
    for s, handler in previous.items():
        signal.signal(s, handler)

    print(summary_text(summary))
    print(f"bag            : {bag_path}")
    print(f"learning curve : {png}")
    print(f"summary        : {summary_path}")
    return 1 if failed or bad else 0


def _positive_minutes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--minutes {text!r}: not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"--minutes {text!r}: must be a finite number > 0")
    return value


def _run_config(text: str) -> Path:
    """The file, checked now: a node refusing it at start-up would end the demo later."""
    from rthcp_core.config import ConfigError, load_config
    try:
        load_config(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(f"--run-config {text!r}: {err}") from None
    return Path(text)


def _domain(text: str) -> int:
    try:
        return validate_domain_id(int(text))
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err) if "must be" in str(err)
                                         else f"--domain-id {text!r}: not an integer") from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rthcp_ros.demo_graph",
        description="The live rthcp graph on the twin, one process per node, learning.")
    parser.add_argument("--output", type=Path, default=Path("runs/demo_graph"),
                        help="bags, checkpoints, logs, learning curve, summary.json")
    parser.add_argument("--minutes", type=_positive_minutes, default=15.0,
                        help="minutes of control after the graph is up (default 15)")
    parser.add_argument("--domain-id", type=_domain, default=None,
                        help="ROS_DOMAIN_ID of the graph (default: a free one in 100..200)")
    parser.add_argument("--run-config", type=_run_config, default=None,
                        help="a RunConfig YAML for the nodes (as config/train.yaml; e.g. "
                             "task.velocity_estimate: filter); default: the defaults")
    parser.add_argument("--algorithm", choices=ALGORITHMS, default=None,
                        help="the method the planner and learner run (default: the node "
                             "files', rthcp); rtpets and rttdmpc take their CPU preset "
                             "(config/<algorithm>_cpu.yaml) unless --run-config is given")
    args = parser.parse_args(argv)
    run_config = args.run_config
    if run_config is None and args.algorithm in CPU_PRESETS:
        run_config = REPO / CPU_PRESETS[args.algorithm]
    domain_id = args.domain_id if args.domain_id is not None else pick_domain_id(random.Random())
    return run_demo(args.output, args.minutes, domain_id, run_config, args.algorithm)


if __name__ == "__main__":
    sys.exit(main())
