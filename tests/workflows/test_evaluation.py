"""Closed-loop evaluation's figures: the Wilson interval and the summary of simulator rollouts."""

import pytest

from expres.services.workflows.evaluation import EvalSpec, format_summary, summarise, wilson_interval


def test_wilson_interval_hand_values():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(24, 30)  # p = 0.8
    assert low == pytest.approx(0.6269, abs=1e-3) and high == pytest.approx(0.9050, abs=1e-3)


def test_summary_has_the_sim_rollout_shape():
    results = [
        {"task": "stack_bowls", "seed": 1, "success": True, "steps": 20, "queries": 5, "wall_s": 1.0},
        {"task": "stack_bowls", "seed": 2, "success": False, "steps": 100, "queries": 25, "wall_s": 3.0},
    ]
    summary = summarise(results, ["stack_bowls"], "target", 1, EvalSpec(None, None, None), 4.0)
    row = summary["results"]["stack_bowls"]
    assert summary["domain"] == "target" and summary["policy"] == "embedded"
    assert (row["successes"], row["episodes"], row["mean_steps"]) == (1, 2, 60.0)
    assert summary["overall"]["success_rate"] == 0.5
    assert "1/2" in format_summary(summary)
