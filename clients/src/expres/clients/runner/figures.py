"""PNG figures from a results dict: learning curves, success bars, and the secondary measurements."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from expres.clients.runner import stats
from expres.clients.runner.config import SPLITS
from expres.clients.runner.labels import SPLIT_SHORT, label

CURVE_WINDOW = 10  # the paper's Figure 3 smoothing


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curves(results: Mapping[str, Any], path: Path) -> Path | None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    drawn = False
    for model in stats.models_of(results):
        mean, se = stats.learning_curve(results, model, CURVE_WINDOW)
        if mean.size == 0:
            continue
        x = np.arange(1, mean.size + 1)
        (line,) = ax.plot(x, 100 * mean, label=label(model), linewidth=2 if model == "full" else 1.3)
        if np.any(se > 0):
            ax.fill_between(x, 100 * (mean - se), 100 * (mean + se), color=line.get_color(), alpha=0.15)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    return _save_curve(
        plt,
        fig,
        ax,
        path,
        "Evaluation rollout (in-distribution, then OOD)",
        "Cumulative success rate (%)",
        f"Cumulative success over rollouts (moving average, window {CURVE_WINDOW})",
    )


def _save_curve(plt: Any, fig: Any, ax: Any, path: Path, xlabel: str, ylabel: str, title: str) -> Path:
    """Labels, the 0-100 % axis, grid and legend of a success curve; writes and closes the figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def success_bars(results: Mapping[str, Any], path: Path) -> Path | None:
    plt = _pyplot()
    models = stats.models_of(results)
    splits = [s for s in SPLITS if any(r["split"] == s for r in results.get("rollouts", []))]
    if not models or not splits:
        return None
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(models) + 2), 4.2))
    width = 0.8 / len(splits)
    x = np.arange(len(models))
    for index, split in enumerate(splits):
        summaries = [stats.split_summary(results, m, split) for m in models]
        means = [100 * (s.mean or 0.0) for s in summaries]
        errors = [100 * (s.se or 0.0) for s in summaries]
        ax.bar(
            x + (index - (len(splits) - 1) / 2) * width,
            means,
            width,
            yerr=errors,
            capsize=3,
            label=SPLIT_SHORT[split],
        )
    ax.set_xticks(x, [label(m) for m in models], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("Success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title("Success rate per method (mean ± SE over seeds)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def secondary(results: Mapping[str, Any], path: Path) -> Path | None:
    """Adaptation wall time, triplet-branch fraction, retrieval quality, storage per experience."""
    adaptations = results.get("adaptations", [])
    retrieval = results.get("retrieval", [])
    memory = results.get("memory", [])
    if not (adaptations or retrieval or memory):
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    models = [m for m in stats.models_of(results) if any(a["model"] == m for a in adaptations)]
    names = [label(m) for m in models]

    ax = axes[0, 0]
    times = [stats.adaptation_summary(results, m, "wall_time_s") for m in models]
    ax.bar(names, [t.mean or 0 for t in times], yerr=[t.se or 0 for t in times], capsize=3, color="tab:blue")
    ax.set_ylabel("seconds")
    ax.set_title("Adaptation wall time (trainer)")

    ax = axes[0, 1]
    measured = [(label(m), stats.adaptation_summary(results, m, "triplet_fraction")) for m in models]
    measured = [(name, f) for name, f in measured if f.mean is not None]  # methods without THCL have none
    ax.bar(
        [n for n, _ in measured],
        [100 * (f.mean or 0) for _, f in measured],
        yerr=[100 * (f.se or 0) for _, f in measured],
        capsize=3,
        color="tab:purple",
    )
    ax.axhline(78, color="gray", linestyle="--", linewidth=1, label="paper: 78%")
    ax.set_ylim(0, 100)
    ax.set_ylabel("% of batches")
    ax.set_title("Batches that took the triplet branch")
    ax.legend(fontsize=8)
    for axis in (axes[0, 0], axes[0, 1]):
        axis.tick_params(axis="x", labelrotation=25, labelsize=7)

    ax = axes[1, 0]
    splits = [s for s in ("in_distribution", "ood") if any(r["split"] == s for r in retrieval)]
    x = np.arange(len(splits))
    for offset, (field, name) in zip(
        (-0.27, 0.0, 0.27),
        (
            ("mean_topk_similarity", "top-5 similarity"),
            ("random_similarity", "random sampling"),
            ("same_task_fraction", "same task (top-5)"),
        ),
        strict=True,
    ):
        values = [stats.retrieval_summary(results, s, field) for s in splits]
        ax.bar(
            x + offset,
            [v.mean or 0 for v in values],
            0.27,
            yerr=[v.se or 0 for v in values],
            capsize=3,
            label=name,
        )
    ax.set_xticks(x, [SPLIT_SHORT[s] for s in splits])
    ax.set_ylim(min(0.0, *(r.get("random_similarity", 0) or 0 for r in retrieval)) if retrieval else 0, 1.05)
    ax.set_title("Retrieval quality (paper: 0.91 vs 0.53; 89% / 85%)")
    ax.legend(fontsize=7)

    ax = axes[1, 1]
    stored = stats.memory_summary(results, "bytes_per_experience").mean
    raw = stats.memory_summary(results, "raw_bytes_per_experience").mean
    if stored and raw:
        ax.bar(["stored (embedding)", "raw image + actions"], [stored, raw], color=["tab:green", "tab:gray"])
        ax.set_yscale("log")
        ax.set_title(f"Bytes per experience ({raw / stored:.1f}:1)")
    else:
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sweep_plot(results: Mapping[str, Any], path: Path) -> Path | None:
    sweep = results.get("config", {}).get("sweep")
    if not sweep:
        return None
    models = [m for m in stats.models_of(results) if m.startswith(f"{sweep}=")]
    if not models:
        return None
    plt = _pyplot()
    values = [float(m.split("=", 1)[1]) for m in models]
    fig, ax = plt.subplots(figsize=(6, 4))
    for split in ("in_distribution", "ood"):
        summaries = [stats.split_summary(results, m, split) for m in models]
        ax.errorbar(
            values,
            [100 * (s.mean or 0) for s in summaries],
            yerr=[100 * (s.se or 0) for s in summaries],
            marker="o",
            capsize=3,
            label=SPLIT_SHORT[split],
        )
    ax.set_xlabel("β" if sweep == "beta" else "k")
    ax.set_ylabel("Success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title("Sensitivity")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def online_curves(results: Mapping[str, Any], path: Path) -> Path | None:
    """The paper's learning-curve figure for the online loop: success per round, methods side by side
    (on the fixed evaluation layouts when they were measured, else the rounds' own attempts)."""
    methods = stats.online_methods(results)
    if not methods:
        return None
    of = "online_evaluations" if results.get("online_evaluations") else "online_attempts"
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    rounds: set[int] = set()
    for method in methods:
        curve = stats.online_curve(results, method, of)
        x = np.array([cycle for cycle, _, _ in curve])
        rounds |= set(x.tolist())
        mean = np.array([m.mean if m.mean is not None else np.nan for _, m, _ in curve])
        se = np.array([m.se if m.se is not None else 0.0 for _, m, _ in curve])
        (line,) = ax.plot(
            x, 100 * mean, marker="o", label=label(method), linewidth=2 if method == "full" else 1.3
        )
        if np.any(se > 0):
            ax.fill_between(x, 100 * (mean - se), 100 * (mean + se), color=line.get_color(), alpha=0.15)
    ax.set_xticks(sorted(rounds))
    measured = "fixed evaluation layouts" if of == "online_evaluations" else "the round's own attempts"
    return _save_curve(
        plt,
        fig,
        ax,
        path,
        "Adaptation cycles (0: base policy)",
        f"Success in target, {measured} (%)",
        "Online loop: the robot's own outcomes drive each adaptation",
    )


def write_figures(results: Mapping[str, Any], out_dir: Path) -> list[Path]:
    written = [
        online_curves(results, out_dir / "online_curve.png"),
        learning_curves(results, out_dir / "learning_curve.png"),
        success_bars(results, out_dir / "success_bars.png"),
        secondary(results, out_dir / "secondary.png"),
        sweep_plot(results, out_dir / "sweep.png"),
    ]
    return [p for p in written if p is not None]
