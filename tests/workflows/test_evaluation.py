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


def test_run_jobs_answers_each_job_in_order_as_evaluate_does():
    from expres.services.workflows.evaluation import EvalJob, evaluate, run_jobs

    jobs = [EvalJob("knock_over_can", "target", 100_001), EvalJob("knock_over_can", "target", 100_000)]
    results = run_jobs(jobs, EvalSpec(None, None, None), workers=1)
    assert [r["seed"] for r in results] == [100_001, 100_000]
    summary = evaluate(["knock_over_can"], "target", 2, seed=100_000, workers=1)
    expected = summary["results"]["knock_over_can"]["successes"]
    assert sum(r["success"] for r in results) == expected


def test_a_recorded_job_keeps_each_query_step_and_every_executed_action():
    from expres.services.policy.embedded import load_policy
    from expres.services.workflows.evaluation import EvalJob, run_jobs

    (result,) = run_jobs(
        [EvalJob("knock_over_can", "target", 100_000, record=True)], EvalSpec(None, None, None), 1
    )
    rollout = result["rollout"]
    policy = load_policy(None)
    size = policy.checkpoint.config.encoder.image_size
    assert rollout["executed"].shape == (result["steps"], 7)
    assert (
        rollout["frames"].shape == (result["queries"], size, size, 3)
        and rollout["frames"].dtype.name == "uint8"
    )
    assert rollout["states"].shape == (result["queries"], policy.state_dim)
    # The receding horizon asks every execute_steps steps, from the first.
    assert rollout["query_steps"] == list(range(0, result["steps"], policy.execute_steps))
    assert rollout["instruction"]
    (plain,) = run_jobs([EvalJob("knock_over_can", "target", 100_000)], EvalSpec(None, None, None), 1)
    assert "rollout" not in plain and plain["success"] == result["success"]
