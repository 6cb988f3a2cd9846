"""What the project writes as a LeRobotDataset v3 reads back equal (PNG exactly, AV1 within its loss),
in the layout LeRobot writes (compared with the LeRobot-written fixture), and appends after a restart.
That LeRobot itself loads it is the interop test's part (tests/interop)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from expres.clients.cli import main as expres_main
from expres.clients.data import LeRobotDataset
from expres.clients.data.transfer import CAMERA_KEY, rollout_writer

FIXTURE = Path(__file__).resolve().parent / "lerobot_fixture"


def episodes(seed: int, count: int, size: int = 32) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    made = []
    for index in range(count):
        length = 5 + 3 * index
        # Smooth frames (AV1 keeps them) that differ from step to step.
        base = rng.integers(0, 200, size=(1, 1, 1, 3))
        ramp = np.linspace(0, 50, length).reshape(length, 1, 1, 1)
        frames = np.broadcast_to(base + ramp, (length, size, size, 3)).astype(np.uint8).copy()
        made.append(
            {
                "frames": frames,
                "actions": rng.uniform(-0.05, 0.05, size=(length, 7)).astype(np.float32),
                "states": rng.normal(size=(length, 18)).astype(np.float32),
            }
        )
    return made


@pytest.mark.parametrize("images", ["image", "video"])
def test_written_episodes_read_back_equal(tmp_path: Path, images: str) -> None:
    written = episodes(0, 3)
    writer = rollout_writer(tmp_path / "out", image_size=32, images=images)
    for index, episode in enumerate(written):
        writer.add_episode(
            {CAMERA_KEY: episode["frames"]},
            episode["actions"],
            "knock over the pringles can" if index != 1 else "stack all the bowls",
            states=episode["states"],
            success=index == 0,
            expres_task="knock_over_can" if index != 1 else "stack_bowls",
            domain="target",
            env_seed=100 + index,
            policy="expert",
        )
    writer.finish()
    dataset = LeRobotDataset(tmp_path / "out")
    assert list(dataset.episodes) == [0, 1, 2]
    assert dataset.task_names == {0: "knock over the pringles can", 1: "stack all the bowls"}
    for index, episode in enumerate(written):
        read = dataset.read_episode(index, [CAMERA_KEY], ["action", "observation.state", "next.success"])
        np.testing.assert_array_equal(read.columns["action"].astype(np.float32), episode["actions"])
        np.testing.assert_array_equal(read.columns["observation.state"].astype(np.float32), episode["states"])
        frames = read.frames[CAMERA_KEY]
        if images == "image":
            np.testing.assert_array_equal(frames, episode["frames"])
        else:
            assert np.abs(frames.astype(int) - episode["frames"].astype(int)).mean() < 3.0
        assert read.columns["next.success"].reshape(-1).tolist() == [False] * (len(frames) - 1) + [index == 0]
        assert dataset.meta(index).extra["domain"] == "target"
        assert dataset.meta(index).extra["env_seed"] == 100 + index
        assert dataset.meta(index).extra["success"] == (index == 0)


def test_the_layout_is_the_one_lerobot_writes(tmp_path: Path) -> None:
    """Every metadata column, file path and info key of the LeRobot-written fixture is in ours too, with
    the same types (LeRobot's loader reads them by name)."""
    writer = rollout_writer(tmp_path / "out", image_size=64, images="video")
    episode = episodes(1, 1, size=64)[0]
    writer.add_episode({CAMERA_KEY: episode["frames"]}, episode["actions"], "t", states=episode["states"])
    writer.finish()
    ours, theirs = tmp_path / "out", FIXTURE
    their_info, our_info = (json.loads((root / "meta/info.json").read_text()) for root in (theirs, ours))
    assert set(their_info) <= set(our_info)
    assert our_info["codebase_version"] == their_info["codebase_version"] == "v3.0"
    assert their_info["features"][CAMERA_KEY] == our_info["features"][CAMERA_KEY]
    for name in ("action", "timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert our_info["features"][name]["dtype"] == their_info["features"][name]["dtype"]
        assert list(our_info["features"][name]["shape"]) == list(their_info["features"][name]["shape"])
    for relative in (
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ):
        their_schema, our_schema = (pq.read_schema(root / relative) for root in (theirs, ours))
        for field in their_schema:
            if field.name.startswith("stats/") or field.name == "observation.state":
                continue
            assert field.name in our_schema.names, (relative, field.name)
            assert our_schema.field(field.name).type == field.type, (relative, field.name)
    assert (ours / f"videos/{CAMERA_KEY}/chunk-000/file-000.mp4").is_file()
    their_stats, our_stats = (json.loads((root / "meta/stats.json").read_text()) for root in (theirs, ours))
    assert set(their_stats[CAMERA_KEY]) == set(our_stats[CAMERA_KEY])
    assert np.shape(our_stats[CAMERA_KEY]["mean"]) == np.shape(their_stats[CAMERA_KEY]["mean"]) == (3, 1, 1)


def test_a_new_writer_appends_to_a_dataset(tmp_path: Path) -> None:
    first, second = episodes(2, 2), episodes(3, 1)
    writer = rollout_writer(tmp_path / "out", image_size=32, images="image")
    for episode in first:
        writer.add_episode({CAMERA_KEY: episode["frames"]}, episode["actions"], "a", states=episode["states"])
    writer.finish()
    again = rollout_writer(tmp_path / "out", image_size=32, images="image")
    assert len(again) == 2
    again.add_episode(
        {CAMERA_KEY: second[0]["frames"]}, second[0]["actions"], "b", states=second[0]["states"]
    )
    again.finish()
    dataset = LeRobotDataset(tmp_path / "out")
    assert list(dataset.episodes) == [0, 1, 2]
    assert dataset.meta(2).from_index == sum(len(e["actions"]) for e in first)
    read = dataset.read_episode(2, [CAMERA_KEY], ["action"])
    np.testing.assert_array_equal(read.columns["action"].astype(np.float32), second[0]["actions"])
    assert read.tasks[0] == "b"


@pytest.mark.slow
def test_sim_record_writes_the_experts_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demos"
    code = expres_main(
        [
            "sim",
            "record",
            "--format",
            "lerobot",
            "--out",
            str(out),
            "--task",
            "knock_over_can",
            "--domain",
            "target",
            "--episodes",
            "2",
            "--image-size",
            "48",
            "--images",
            "image",
        ]
    )
    assert code == 0, capsys.readouterr()
    dataset = LeRobotDataset(out)
    assert list(dataset.episodes) == [0, 1]
    assert set(dataset.task_names.values()) == {"knock over the pringles can"}
    for index in (0, 1):
        meta = dataset.meta(index)
        assert meta.extra["success"] is True and meta.extra["expres_task"] == "knock_over_can"
        read = dataset.read_episode(index, [CAMERA_KEY], ["action", "observation.state"])
        assert read.frames[CAMERA_KEY].shape == (meta.length, 48, 48, 3)
        assert read.columns["observation.state"].shape == (meta.length, 18)
