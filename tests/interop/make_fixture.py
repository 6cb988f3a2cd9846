"""Rebuilds tests/data/lerobot_fixture: two scripted-expert episodes of the simulator written by
LeRobot 0.4.4's own LeRobotDataset.create / add_frame / save_episode (AV1 video, as LeRobot writes it),
and tests/data/lerobot_fixture_expected.npz, what was recorded (every action and state, and the frames
at the first, middle and last step of each episode) for the fast suite to compare the import against.

    python tests/interop/make_fixture.py      # the project's venv; it runs the interop venv's python
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FIXTURE = HERE.parent / "data" / "lerobot_fixture"
EXPECTED = HERE.parent / "data" / "lerobot_fixture_expected.npz"
EPISODES = (("knock_over_can", 0), ("place_mug_in_bowl", 1))  # (task, seed) in the `target` domain
IMAGE_SIZE = 64


def interop_python() -> str:
    result = subprocess.run(
        [str(HERE.parent.parent / "scripts" / "interop_env.sh")], check=True, capture_output=True, text=True
    )
    return result.stdout.strip().splitlines()[-1]


def sample_points(length: int) -> list[int]:
    return sorted({0, length // 2, length - 1})


def main() -> int:
    from expres.clients.sim import run_expert_episode

    arrays: dict[str, np.ndarray] = {}
    expected: dict[str, np.ndarray] = {}
    for index, (task, seed) in enumerate(EPISODES):
        demo = run_expert_episode(task, "target", seed, image_size=IMAGE_SIZE)
        if not demo["success"]:
            raise SystemExit(f"the expert failed {task} seed {seed}; pick another seed")
        steps = len(demo["actions"])
        arrays[f"images_{index}"] = demo["images"][:steps]
        arrays[f"states_{index}"] = demo["states"][:steps]
        arrays[f"actions_{index}"] = demo["actions"]
        arrays[f"task_{index}"] = np.array(demo["instruction"])
        points = sample_points(steps)
        expected[f"actions_{index}"] = demo["actions"]
        expected[f"states_{index}"] = demo["states"][:steps]
        expected[f"frame_steps_{index}"] = np.array(points)
        expected[f"frames_{index}"] = demo["images"][points]
        expected[f"task_{index}"] = np.array(demo["instruction"])
    with tempfile.TemporaryDirectory() as scratch:
        source = Path(scratch) / "episodes.npz"
        np.savez(source, **arrays)
        if FIXTURE.exists():
            shutil.rmtree(FIXTURE)
        subprocess.run(
            [
                interop_python(),
                str(HERE / "lerobot_side.py"),
                "write",
                str(source),
                str(FIXTURE),
                "--repo-id",
                "expres/lerobot-fixture",
            ],
            check=True,
        )
    np.savez_compressed(EXPECTED, **expected)
    size = sum(p.stat().st_size for p in FIXTURE.rglob("*") if p.is_file())
    print(f"{FIXTURE}: {size / 1024:.0f} KiB; {EXPECTED}: {EXPECTED.stat().st_size / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
