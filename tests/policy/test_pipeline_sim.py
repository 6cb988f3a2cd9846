"""The real pipeline on the simulator at a tiny size: collect -> stage A -> stage B -> checkpoint -> eval."""

import json
from pathlib import Path

import pytest

from clients.cli import main
from services.policy.embedded import load_policy

pytest.importorskip("mujoco")


@pytest.mark.slow
def test_tiny_pretrain_then_eval_end_to_end(tmp_path: Path, capsys):
    out = tmp_path / "run"
    assert main(["pretrain", "--tiny", "--out", str(out), "--threads", "1", "--dagger-rounds", "1"]) == 0
    for name in (
        "checkpoint/config.json",
        "checkpoint/model.safetensors",
        "report.json",
        "report.md",
        "loss_curve.png",
        "success_vs_time.png",
    ):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert [e["label"] for e in report["evaluations"]] == [
        "stage_a",
        "stage_b",
        "dagger_1",
        "dagger_1_frozen",
    ]
    policy = load_policy(out / "checkpoint")
    assert policy.state_dim == 18 and policy.execute_steps == 4
    capsys.readouterr()
    code = main(
        [
            "eval",
            "--checkpoint",
            str(out / "checkpoint"),
            "--task",
            "knock_over_can",
            "--episodes",
            "2",
            "--workers",
            "1",
            "--json",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    row = summary["results"]["knock_over_can"]
    assert row["episodes"] == 2 and 0 <= row["successes"] <= 2 and summary["seed"] == 100_000
