"""LeRobot 0.4.4's own code on both sides of `expres data` (`pytest -m interop`, docs/testing.md).

LeRobot runs in the interop venv (scripts/interop_env.sh: LeRobot with its own torch), never in the
project's; this module drives it through tests/interop/lerobot_side.py in a subprocess:
- a dataset written by LeRobot's LeRobotDataset.create / add_frame / save_episode is imported with
  `expres data import` into a running stack, and an adaptation job trains on it;
- a dataset the project exports is opened by LeRobotDataset (video_backend="pyav"), and its frames,
  actions and tasks equal what was recorded.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from expres.clients.cli import main as expres_main
from expres.clients.data import LeRobotDataset
from expres.clients.data.transfer import CAMERA_KEY
from expres.clients.sdk import ExpresClient, MemoryClient
from expres.clients.supervisor import LocalStack

pytestmark = [pytest.mark.interop, pytest.mark.integration, pytest.mark.slow]
HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TASK = "knock_over_can"
SITE = "target"


@pytest.fixture(scope="module")
def lerobot_python() -> str:
    given = os.environ.get("EXPRES_INTEROP_PYTHON")
    if given:
        return given
    made = subprocess.run([str(ROOT / "scripts" / "interop_env.sh")], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.fail(f"scripts/interop_env.sh failed:\n{made.stderr[-3000:]}")
    return made.stdout.strip().splitlines()[-1]


def lerobot(python: str, *args: str) -> str:
    done = subprocess.run([python, str(HERE / "lerobot_side.py"), *args], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-4000:]
    print(done.stdout, end="")
    return done.stdout


def expert_npz(path: Path, episodes: int, image_size: int) -> dict[str, np.ndarray]:
    from expres.clients.sim import run_expert_episode

    arrays: dict[str, np.ndarray] = {}
    seed = 0
    while len(arrays) < 4 * episodes:
        demo = run_expert_episode(TASK, SITE, 1000 + seed, image_size=image_size)
        seed += 1
        if not demo["success"]:
            continue
        index = len(arrays) // 4
        steps = len(demo["actions"])
        arrays[f"images_{index}"] = demo["images"][:steps]
        arrays[f"states_{index}"] = demo["states"][:steps]
        arrays[f"actions_{index}"] = demo["actions"]
        arrays[f"task_{index}"] = np.array(demo["instruction"])
    np.savez(path, **arrays)
    return arrays


def test_a_lerobot_written_dataset_is_imported_and_trained_on(lerobot_python: str, tmp_path: Path) -> None:
    recorded = expert_npz(tmp_path / "episodes.npz", episodes=4, image_size=96)
    dataset = tmp_path / "teleop"
    lerobot(lerobot_python, "write", str(tmp_path / "episodes.npz"), str(dataset))
    env = {"EXPRES_AUTO_ADAPT": "false", "EXPRES_POLL_S": "0.2", "EXPRES_ADAPTER_POLL_S": "0.2"}
    with LocalStack(tmp_path / "stack", env) as stack:
        stack.memory.start(wait_for="/readyz")
        inference = stack.service("inference").start(wait_for="/readyz")
        stack.service("trainer").start(wait_for="/readyz")
        assert expres_main(["data", "import", str(dataset), "--site", SITE, "--url", inference.url]) == 0
        # A second run is a resume: everything is already stored.
        assert (
            expres_main(["data", "import", str(dataset), "--site", SITE, "--url", inference.url, "--json"])
            == 0
        )
        with MemoryClient(stack.memory.url) as memory:
            stored = list(memory.iter_experiences(domain=SITE, source="demonstration", limit=500))
        assert len(stored) == sum(len(recorded[f"actions_{i}"]) for i in range(4))
        assert {e.task for e in stored} == {TASK}
        with ExpresClient(inference.url, timeout=60.0) as robot:
            job = robot.create_adaptation(method="full", site=SITE)
            done = robot.wait_for_adaptation(job.id, timeout=600)
        assert done.state == "succeeded", done
        print(f"adaptation {done.id} on the imported demonstrations: {done.state}, gate {done.gate}")


@pytest.mark.parametrize("images", ["video", "image"])
def test_a_project_export_loads_in_lerobot_with_equal_frames_and_actions(
    lerobot_python: str, tmp_path: Path, images: str
) -> None:
    out = tmp_path / "export"
    code = expres_main(
        [
            "data",
            "export",
            str(out),
            "--task",
            TASK,
            "--domain",
            SITE,
            "--episodes",
            "3",
            "--image-size",
            "64",
            "--images",
            images,
        ]
    )
    assert code == 0
    ours = LeRobotDataset(out)
    lerobot(lerobot_python, "read", str(out), str(tmp_path / "loaded.npz"))
    loaded = np.load(tmp_path / "loaded.npz")
    assert sorted(int(loaded[k]) for k in loaded.files if k.startswith("episode_index_")) == [0, 1, 2]
    for index in ours.episodes:
        # What was recorded, as the project's own reader gives it back (PNG: the recording itself).
        recorded = ours.read_episode(index, [CAMERA_KEY], ["action", "observation.state"])
        np.testing.assert_array_equal(
            loaded[f"actions_{index}"], recorded.columns["action"].astype(np.float32)
        )
        np.testing.assert_array_equal(
            loaded[f"states_{index}"], recorded.columns["observation.state"].astype(np.float32)
        )
        assert str(loaded[f"task_{index}"]) == recorded.tasks[0] == "knock over the pringles can"
        frames = loaded[f"images_{index}"].astype(int)
        mine = recorded.frames[CAMERA_KEY].astype(int)
        assert frames.shape == mine.shape
        # LeRobot hands frames as floats in [0, 1]: back to uint8 they are the same pixels (PNG) or
        # the same decoded video frames (both decoders read the same AV1 stream).
        assert np.abs(frames - mine).max() <= 1, np.abs(frames - mine).max()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-m", "interop", "-s"]))
