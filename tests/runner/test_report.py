"""The report writer from a small recorded result (tests/runner/data/small_results.json: 2 seeds,
2 tasks, base / naive / full); the expected figures are worked out by hand from that file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from expres.clients.runner import stats
from expres.clients.runner.report import counts_table, render_markdown, summary_table, write_report

DATA = Path(__file__).parent / "data" / "small_results.json"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def results() -> dict[str, Any]:
    return json.loads(DATA.read_text())


def test_counts_table_has_paper_rows_summed_over_seeds(results: dict[str, Any]) -> None:
    text = "\n".join(counts_table(results, "in_distribution"))
    assert "| Task | Trials | Base (no adaptation) | Naive LoRA FT (-CRE) | ExpReS (full) |" in text
    assert "| Place white mug in bowl | 8 | 4/8 | 6/8 | **8/8** |" in text
    assert "| Stack all bowls | 8 | 2/8 | 6/8 | **7/8** |" in text
    assert "| **Total** | 16 | 6/16 | 12/16 | **15/16** |" in text
    assert "| **Success rate** |  | 37.5% | 75.0% | **93.8%** |" in text


def test_ood_rows_use_the_ood_task_names(results: dict[str, Any]) -> None:
    text = "\n".join(counts_table(results, "ood"))
    assert "| Place mug (new bg) | 4 | 0/4 | 0/4 | **4/4** |" in text
    assert "| Stack bowls (unseen) | 4 | **2/4** | 0/4 | **2/4** |" in text


def test_summary_reports_mean_and_standard_error_over_seeds(results: dict[str, Any]) -> None:
    text = "\n".join(summary_table(results))
    assert "| Method | In-dist | OOD | Source | Avg. |" in text
    # full in-distribution: 7/8 and 8/8 -> 93.75 +- 6.25
    assert "| ExpReS (full) | **93.8 ± 6.2** |" in text
    # base in-distribution: 3/8 on both seeds -> no spread
    assert "| Base (no adaptation) | 37.5 ± 0.0 |" in text


def test_markdown_has_every_section(results: dict[str, Any]) -> None:
    text = render_markdown(results, ["learning_curve.png"])
    for heading in (
        "## Physical-robot-style table",
        "## Per-method summary",
        "## Adaptation",
        "## Retrieval quality",
        "## Storage",
        "## Protocol",
        "![learning_curve](learning_curve.png)",
    ):
        assert heading in text
    assert "expres experiment --seeds 2" in text
    assert "2 min 05 s" in text
    assert "Sensitivity" not in text  # no sweep in this run
    # adaptation: full passed the gate on both seeds, trained 30 and 32 s
    assert "| ExpReS (full) | 31.0 ± 1.0 s |" in text
    assert "2/2 |" in text
    assert "| In-dist | 0.900 ± 0.000 | 0.500 ± 0.000 | 82.5 ± 2.5 | 20 |" in text
    assert "| 4400 ± 0 B | 150900 ± 0 B | 34.3 ± 0.0:1 |" in text


def test_sweep_table_appears_for_a_sweep(results: dict[str, Any]) -> None:
    results["config"]["sweep"] = "beta"
    for rollout in results["rollouts"]:
        if rollout["model"] == "full":
            rollout["model"] = "beta=1"
    results["models"] = ["base", "naive", "beta=1"]
    text = render_markdown(results)
    assert "## Sensitivity" in text
    assert "| 1 | 93.8 ± 6.2 |" in text


def test_write_report_writes_markdown_and_pngs(results: dict[str, Any], tmp_path: Path) -> None:
    written = write_report(results, tmp_path)
    names = {p.name for p in written}
    assert {"results.md", "learning_curve.png", "success_bars.png", "secondary.png"} <= names
    for path in written:
        if path.suffix == ".png":
            data = path.read_bytes()
            assert data.startswith(PNG_MAGIC) and len(data) > 5_000
    assert "![success_bars](success_bars.png)" in (tmp_path / "results.md").read_text()


def test_report_of_empty_results_does_not_crash(tmp_path: Path) -> None:
    written = write_report({"run_id": "empty", "rollouts": []}, tmp_path)
    assert [p.name for p in written] == ["results.md"]


def test_learning_curve_is_cumulative_rate_smoothed(results: dict[str, Any]) -> None:
    mean, se = stats.learning_curve(results, "full", window=1)
    # seed 0, curve order: episode-major over tasks, in-distribution then OOD (12 rollouts)
    seed0 = [
        r for r in results["rollouts"] if r["seed"] == 0 and r["model"] == "full" and r["split"] != "source"
    ]
    ordered = [float(r["success"]) for r in stats.curve_order(seed0)]
    expected0 = np.cumsum(ordered) / np.arange(1, 13)
    assert mean.shape == (12,) and se.shape == (12,)
    seed1 = [
        r for r in results["rollouts"] if r["seed"] == 1 and r["model"] == "full" and r["split"] != "source"
    ]
    expected1 = np.cumsum([float(r["success"]) for r in stats.curve_order(seed1)]) / np.arange(1, 13)
    np.testing.assert_allclose(mean, (expected0 + expected1) / 2)


def test_moving_average_and_mean_se() -> None:
    np.testing.assert_allclose(stats.moving_average([0, 1, 1, 0], 2), [0, 0.5, 1, 0.5])
    summary = stats.mean_se([0.5, 1.0])
    assert summary.mean == pytest.approx(0.75) and summary.se == pytest.approx(0.25)
    assert stats.mean_se([0.4]).se is None and stats.mean_se([0.4]).percent() == "40.0"
    assert stats.mean_se([None]).percent() == "—"
