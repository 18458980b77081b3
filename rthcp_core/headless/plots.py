"""The two figures a run leaves behind: learning curve (paper Fig. 4) and trajectory (Fig. 5);
and the learning curves of several runs side by side (``rthcp compare``)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def learning_curve(rows: list[dict], path: Path, title: str, threshold: float = 300.0,
                   others: dict[str, list[dict]] | None = None) -> Path:
    """Evaluation return vs environment steps, mean +- std over evaluation episodes."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, series in {title: rows, **(others or {})}.items():
        steps = np.array([r["step"] for r in series])
        mean = np.array([r["eval_return_mean"] for r in series])
        std = np.array([r["eval_return_std"] for r in series])
        ax.plot(steps, mean, marker="o", label=label)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    return save_returns_plot(fig, ax, path, threshold, "environment steps", "evaluation return",
                             legend_loc="lower right")


def grouped_learning_curves(groups: dict[str, list[list[dict]]], path: Path,
                            threshold: float | list[float] = 300.0) -> Path:
    """Evaluation return vs environment steps of several runs, one colour per group (the
    seeds of one configuration), so a group's spread over seeds shows. ``threshold``: one
    success return, or each group's where they differ (one line each)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for index, (label, curves) in enumerate(groups.items()):
        for i, rows in enumerate(curves):
            ax.plot([r["step"] for r in rows], [r["eval_return_mean"] for r in rows],
                    color=f"C{index % 10}", marker=".", linewidth=1,
                    label=label if i == 0 else None)
    return save_returns_plot(fig, ax, path, threshold, "environment steps", "evaluation return",
                             legend_loc="lower right")


def save_returns_plot(fig, ax, path: Path, threshold: float | list[float], xlabel: str,
                      ylabel: str, legend_loc: str) -> Path:
    """The frame every returns-vs-experience plot shares: the success threshold(s), returns
    on 0..510 (an episode pays at most 500), legend and grid; then saved and closed."""
    for value in sorted(set(threshold if isinstance(threshold, list) else [threshold])):
        ax.axhline(value, color="grey", linestyle="--", linewidth=1, label=f"return {value:g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 510)
    ax.legend(loc=legend_loc, fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def trajectory(states: np.ndarray, actions: np.ndarray, period_s: float, path: Path,
               title: str) -> Path:
    """Pendulum angle, rotor angle and voltage over one episode."""
    t = np.arange(len(states)) * period_s
    fig, axes = plt.subplots(3, 1, figsize=(6, 5.5), sharex=True)
    axes[0].plot(t, states[:, 1])
    for level in (np.pi, -np.pi):
        axes[0].axhline(level, color="grey", linestyle="--", linewidth=1)
    axes[0].set_ylabel("pendulum alpha (rad)")
    axes[1].plot(t, states[:, 0])
    axes[1].axhline(0.0, color="grey", linestyle="--", linewidth=1)
    axes[1].set_ylabel("rotor theta (rad)")
    axes[2].step(t[:-1], actions, where="post")
    axes[2].set_ylabel("action a (x V_max)")
    axes[2].set_xlabel("time (s)")
    axes[0].set_title(title)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
