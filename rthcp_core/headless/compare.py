"""`rthcp compare`: finished runs side by side, grouped by what their configs differ in.

A study is several ``rthcp train`` runs: seeds x algorithms x d x options. Read by hand,
their numbers are where mistakes creep in (a resumed run's stale evaluation, a seed that
never got there counted as if it had), so this reports them the one way BENCHMARKS.md
does: runs whose saved configs differ only in the seed form a group, labelled by the
fields that tell the groups apart; per group, the median steps to the success return over
its seeds (a seed that never reached it counts as never, not as left out) and each seed's
final-policy figures (paper Table II) from ``<run>/evaluation/evaluation.json``, which
``rthcp evaluate`` writes and ``--evaluate N`` fills in where it is missing or stale.
"""
from __future__ import annotations

import json
import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from rthcp_core.agent.schedule import flat_config
from rthcp_core.headless import trainer
from rthcp_core.storage.checkpoint import list_checkpoints
from rthcp_core.validation import InvalidInput

#: config fields that do not make runs different experiments: the seed is what a group
#: spans, and the thread count changes the speed, not what is learned
NOT_A_VARIANT = ("seed", "torch_threads")

#: shown for a final-policy figure that some evaluation episode has no value of
PARTIAL = "not all"

#: final-policy figures reported per seed, as the evaluation names them
POLICY_FIGURES = ("return", "swing_up_time_s", "rotor_deviation_mean_rad",
                  "rotor_deviation_max_rad", "upright_fraction")


@dataclass(frozen=True)
class Run:
    """One run directory as ``rthcp train`` left it."""

    path: Path
    config: dict[str, Any]            # the saved config.yaml, flattened ("task.period_s")
    summary: dict[str, Any]           # summary.json
    curve: list[dict[str, float]]     # eval.csv (trainer.read_eval_rows): one row per evaluation
    latest_checkpoint: Path | None
    evaluation: dict[str, Any] | None  # <run>/evaluation/evaluation.json, per_episode dropped

    @property
    def seed(self) -> Any:
        return self.config.get("seed")

    @property
    def evaluation_is_current(self) -> bool:
        """Whether the evaluation is of the newest checkpoint (a resumed run has newer ones)
        under the d the run trained with."""
        return self.evaluation is not None and self.stale_because is None

    @property
    def stale_because(self) -> str | None:
        """Why the evaluation does not judge the run's final policy, None if it does (or
        there is none)."""
        if self.evaluation is None:
            return None
        if self.latest_checkpoint is None or Path(str(self.evaluation.get(
                "checkpoint", ""))).name != self.latest_checkpoint.name:
            return "newer checkpoints"
        trained = self.evaluation.get("trained_delay_steps")   # absent before --delay
        ran = self.evaluation.get("delay_steps")
        if trained is not None and ran != trained:
            return f"evaluated at d = {ran}, trained at d = {trained}"
        return None

    def steps_to(self, threshold: float) -> int | None:
        """Environment steps at the first evaluation reaching ``threshold``, None if none did."""
        for row in self.curve:
            if row["eval_return_mean"] >= threshold:
                return int(row["step"])
        return None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise InvalidInput(f"{path}: cannot be read ({err})") from None
    except ValueError as err:
        raise InvalidInput(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise InvalidInput(f"{path}: holds a {type(data).__name__}, expected a JSON object")
    return data


def load_run(path: str | Path) -> Run:
    """A run directory; InvalidInput naming the file when it is not a finished run's."""
    path = Path(path)
    if not path.is_dir():
        raise InvalidInput(f"run directory {str(path)!r}: not a directory")
    missing = [name for name in ("config.yaml", "summary.json", "eval.csv")
               if not (path / name).is_file()]
    if missing:
        raise InvalidInput(f"run directory {str(path)!r} lacks {', '.join(missing)}: not a "
                           "finished `rthcp train` run (a running one writes summary.json "
                           "at its end)")
    try:
        saved = yaml.safe_load((path / "config.yaml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise InvalidInput(f"{path / 'config.yaml'}: cannot be read ({err})") from None
    if not isinstance(saved, dict):
        raise InvalidInput(f"{path / 'config.yaml'}: holds a {type(saved).__name__}, "
                           "expected a mapping")
    evaluation_path = path / "evaluation" / "evaluation.json"
    evaluation = None
    if evaluation_path.is_file():
        evaluation = _read_json(evaluation_path)
        evaluation.pop("per_episode", None)
    checkpoints = list_checkpoints(path / "checkpoints") if (path / "checkpoints").is_dir() \
        else []
    return Run(path=path, config=flat_config(saved), summary=_read_json(path / "summary.json"),
               curve=trainer.read_eval_rows(path / "eval.csv"),
               latest_checkpoint=checkpoints[-1][1] if checkpoints else None,
               evaluation=evaluation)


def evaluate_missing(runs: list[Run], episodes: int) -> list[Run]:
    """The runs, each with an evaluation of its newest checkpoint (made where missing or
    stale, in ``<run>/evaluation``, as ``rthcp evaluate`` would)."""
    done = []
    for run in runs:
        if not run.evaluation_is_current and run.latest_checkpoint is not None:
            trainer.evaluate(run.latest_checkpoint, episodes, run.path / "evaluation")
            run = load_run(run.path)
        done.append(run)
    return done


def variant_fields(runs: list[Run]) -> list[str]:
    """Config fields whose values differ between runs (present in some only counts too)."""
    keys = sorted(set().union(*(run.config for run in runs)))
    return [key for key in keys if key not in NOT_A_VARIANT
            and len({repr(run.config.get(key, "(absent)")) for run in runs}) > 1]


def _label(run: Run, fields: list[str]) -> str:
    fields = fields or ["algorithm", "delay_steps"]    # one group: say what it is
    return " ".join(f"{key}={run.config.get(key, '(absent)')}"
                    for key in fields)


def _policy(run: Run, figure: str) -> float | None:
    """The figure's mean over the evaluation episodes; inf where some episode has none (it
    never swung up: strict JSON stores that mean as null beside a finite_fraction)."""
    value = (run.evaluation or {}).get(figure)
    if not isinstance(value, dict):
        return None
    if value.get("mean") is None and "finite_fraction" in value:
        return math.inf
    return value.get("mean")


def compare(runs: list[Run], threshold: float | None = None) -> dict[str, Any]:
    """Groups and their figures (JSON-able). ``threshold`` defaults to each run's
    ``task.success_return`` (300 unless a config changed it)."""
    if not runs:
        raise InvalidInput("compare: no runs given")
    paths = [run.path.resolve() for run in runs]
    twice = sorted({str(run.path) for run, path in zip(runs, paths) if paths.count(path) > 1})
    if twice:
        raise InvalidInput(f"compare: run(s) {twice} given more than once (a seed counted "
                           "twice would move its group's median)")
    fields = variant_fields(runs)
    groups: dict[str, list[Run]] = {}
    for run in runs:
        groups.setdefault(_label(run, fields), []).append(run)
    rows = []
    for label, members in groups.items():
        members = sorted(members, key=lambda r: repr(r.seed))
        wanted = [threshold if threshold is not None
                  else float(r.config.get("task.success_return", 300.0)) for r in members]
        to_threshold = [r.steps_to(w) for r, w in zip(members, wanted)]
        best = [max((row["eval_return_mean"] for row in r.curve), default=math.nan)
                for r in members]
        rows.append({
            "group": label,
            "runs": [str(r.path) for r in members],
            "seeds": [r.seed for r in members],
            "threshold": sorted(set(wanted)),
            "steps_to_threshold": to_threshold,
            # a seed that never got there is "never" (inf), not dropped: dropping it would
            # make a group that mostly fails look as fast as its one lucky seed
            "median_steps_to_threshold": statistics.median(
                math.inf if s is None else s for s in to_threshold),
            # the d planned with: a calibrated run (delay_steps 0) chose it at its start
            "delay_steps": [r.summary.get("delay_steps") for r in members],
            "steps": [r.summary.get("steps") for r in members],
            "best_eval_return": best,
            "final_eval_return": [r.curve[-1]["eval_return_mean"] if r.curve else math.nan
                                  for r in members],
            "wall_s": [r.summary.get("wall_s") for r in members],
            "evaluated_checkpoint": [Path(str(r.evaluation["checkpoint"])).name
                                     if r.evaluation else None for r in members],
            "evaluation_is_current": [r.evaluation_is_current for r in members],
            "evaluation_stale_because": [r.stale_because for r in members],
            **{f"policy_{figure}": [_policy(r, figure) for r in members]
               for figure in POLICY_FIGURES},
        })
        for figure in POLICY_FIGURES:       # over the seeds evaluated (None: none was)
            values = [v for v in rows[-1][f"policy_{figure}"] if v is not None]
            rows[-1][f"median_policy_{figure}"] = statistics.median(values) if values else None
    return {"variant_fields": fields, "groups": rows}


def _number(value: Any, digits: int, inf: str = "never") -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return inf
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def format_table(result: dict[str, Any]) -> str:
    """The comparison as text: one block per group, one line per seed."""
    lines = []
    for group in result["groups"]:
        median = _number(group["median_steps_to_threshold"], 0)
        lines.append(f"{group['group']}: {len(group['seeds'])} run(s), median steps to "
                     f"return {'/'.join(f'{t:g}' for t in group['threshold'])}: {median}")
        if group["median_policy_return"] is not None:
            evaluated = sum(v is not None for v in group["policy_return"])
            swing_up = _number(group["median_policy_swing_up_time_s"], 2, PARTIAL)
            rotor = _number(group["median_policy_rotor_deviation_mean_rad"], 2, PARTIAL)
            lines.append(f"  final policy, median of {evaluated} evaluated: return "
                         f"{_number(group['median_policy_return'], 1)}, swing-up "
                         f"{swing_up} s, rotor mean {rotor} rad")
        lines.append(f"  {'seed':>6} {'d':>2} {'steps':>7} {'reached':>7} {'best':>6} {'final':>6}"
                     f" | {'policy':>6} {'swing-up s':>10} {'rotor mean':>10}"
                     f" {'rotor max':>9} {'upright':>7}  evaluated")
        for i, seed in enumerate(group["seeds"]):
            to_thr = group["steps_to_threshold"][i]
            checkpoint = group["evaluated_checkpoint"][i]
            note = "-" if checkpoint is None else checkpoint + (
                "" if group["evaluation_is_current"][i]
                else f" (STALE: {group['evaluation_stale_because'][i]})")
            lines.append(
                f"  {seed!s:>6} {_number(group['delay_steps'][i], 0):>2} "
                f"{_number(group['steps'][i], 0):>7} "
                f"{'never' if to_thr is None else to_thr:>7} "
                f"{_number(group['best_eval_return'][i], 1):>6} "
                f"{_number(group['final_eval_return'][i], 1):>6} | "
                f"{_number(group['policy_return'][i], 1):>6} "
                f"{_number(group['policy_swing_up_time_s'][i], 2, PARTIAL):>10} "
                f"{_number(group['policy_rotor_deviation_mean_rad'][i], 2, PARTIAL):>10} "
                f"{_number(group['policy_rotor_deviation_max_rad'][i], 2, PARTIAL):>9} "
                f"{_number(group['policy_upright_fraction'][i], 2, PARTIAL):>7}  {note}")
    if PARTIAL in "\n".join(lines):
        lines.append(f"{PARTIAL}: some evaluation episode never swung up, so the figure has "
                     "no mean (evaluation.json gives the share that did, finite_fraction)")
    if result["variant_fields"]:
        lines.append("groups differ in: " + ", ".join(result["variant_fields"]))
    return "\n".join(lines)


def plot(runs: list[Run], result: dict[str, Any], path: Path) -> Path:
    """Every run's learning curve, one colour per group."""
    from rthcp_core.headless.plots import grouped_learning_curves
    by_path = {str(run.path): run for run in runs}
    curves = {group["group"]: [by_path[p].curve for p in group["runs"]]
              for group in result["groups"]}
    thresholds = [value for group in result["groups"] for value in group["threshold"]]
    return grouped_learning_curves(curves, path, thresholds)
