"""The pre-training report: loss curve and success-vs-training-time PNGs plus a short markdown summary."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def write_report(out_dir: Path, report: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt

    losses = report["losses"]
    fig, ax = plt.subplots(figsize=(7, 4))
    for stage in dict.fromkeys(row["stage"] for row in losses):
        rows = [r for r in losses if r["stage"] == stage]
        ax.plot([r["wall_s"] / 60 for r in rows], [r["bc"] for r in rows], label=f"{stage} L_BC")
        if any(r["aux"] == r["aux"] for r in rows):  # NaN-free: stage with the auxiliary head
            ax.plot([r["wall_s"] / 60 for r in rows], [r["aux"] for r in rows], "--", label=f"{stage} aux")
    ax.set_xlabel("wall time (min)")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title("pre-training loss")
    fig.tight_layout()
    fig.savefig(out_dir / "loss_curve.png", dpi=110)
    plt.close(fig)

    evaluations = report["evaluations"]
    fig, ax = plt.subplots(figsize=(7, 4))
    times = [e["train_wall_s"] / 60 for e in evaluations]
    ax.plot(times, [100 * e["success_rate"] for e in evaluations], "o-", color="black", label="all tasks")
    tasks = list(evaluations[0]["per_task"]) if evaluations else []
    for task in tasks:
        ax.plot(times, [100 * e["per_task"][task] for e in evaluations], ".:", alpha=0.7, label=task)
    ax.set_xlabel("wall time (min)")
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=7)
    ax.set_title("source-domain success vs training time")
    fig.tight_layout()
    fig.savefig(out_dir / "success_vs_time.png", dpi=110)
    plt.close(fig)

    lines = [
        "# Pre-training report",
        "",
        f"- wall time: {report['wall_time_s'] / 60:.1f} min",
        f"- best checkpoint: `{report['best']['label']}` ({100 * report['best']['success_rate']:.0f}% at its evaluation point)",
        "",
        "| point | train wall (min) | success |" + "".join(f" {t} |" for t in tasks),
        "|---|---|---|" + "---|" * len(tasks),
    ]
    for e in evaluations:
        cells = "".join(f" {100 * e['per_task'][t]:.0f}% |" for t in tasks)
        lines.append(
            f"| {e['label']} | {e['train_wall_s'] / 60:.1f} | {100 * e['success_rate']:.0f}% |{cells}"
        )
    lines += [
        "",
        *[f"- {note}" for note in report["notes"]],
        "",
        "![loss](loss_curve.png)",
        "![success](success_vs_time.png)",
        "",
    ]
    (out_dir / "report.md").write_text("\n".join(lines))
