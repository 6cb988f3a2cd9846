"""The real pipeline on the simulator at a tiny size: collect -> stage A -> stage B -> checkpoint -> eval."""

import json
from pathlib import Path

import numpy as np
import pytest

from expres.clients.cli import main
from expres.services.policy.embedded import load_policy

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


@pytest.mark.slow
def test_collected_episodes_carry_their_own_camera_pose_and_none_leaks_into_the_next():
    from expres.clients.sim.domains import CameraRandomization, load_domain
    from expres.services.workflows.pretrain.data import EpisodeJob, collect

    jitter = CameraRandomization(0.04, 4.0)
    jobs = [
        EpisodeJob("knock_over_can", "source", 0, camera=jitter),
        EpisodeJob("knock_over_can", "source", 1, camera=jitter),
        EpisodeJob("knock_over_can", "source", 0),  # same worker, same env: must be back at the nominal pose
    ]
    data = collect(jobs, ["knock_over_can"], encoder_size=32, chunk_size=4, workers=1)
    cameras = [episode["camera"] for episode in data.episodes]
    nominal = load_domain("source").camera.model_dump()
    assert cameras[2] == nominal
    assert cameras[0] != nominal and cameras[1] != nominal and cameras[0] != cameras[1]
    first = data.frames[data.episode_index == 0][0]
    plain = data.frames[data.episode_index == 2][0]
    assert np.abs(first.astype(int) - plain.astype(int)).mean() > 1.0  # same layout, another view
    again = collect(jobs[:1], ["knock_over_can"], encoder_size=32, chunk_size=4, workers=1)
    assert again.episodes[0]["camera"] == cameras[0]  # the pose is the seed's, run after run
