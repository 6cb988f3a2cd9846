"""LeRobot's side of the interop tests: runs in the interop venv (scripts/interop_env.sh), with LeRobot
0.4.4 and its own torch, never the project's; it imports nothing of the project.

    python lerobot_side.py write EPISODES.npz OUT_DIR [--images video|image]
        a LeRobotDataset written by LeRobot's own LeRobotDataset.create / add_frame / save_episode
    python lerobot_side.py read DATASET_DIR OUT.npz
        what LeRobotDataset (video_backend="pyav") loads from a dataset: frames, actions, states, tasks

The npz files hold episodes as `images_<i>` (T, H, W, 3) uint8, `states_<i>` (T, D), `actions_<i>`
(T, 7) and `task_<i>` (the instruction); `read` adds `episode_index_<i>`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
CAMERA = "observation.images.front"


def _episodes(npz: np.lib.npyio.NpzFile) -> list[int]:
    return sorted(int(name.split("_")[1]) for name in npz.files if name.startswith("images_"))


def write(args: argparse.Namespace) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data = np.load(args.episodes)
    indices = _episodes(data)
    first = data[f"images_{indices[0]}"]
    state_dim = data[f"states_{indices[0]}"].shape[1]
    features = {
        CAMERA: {
            "dtype": args.images,
            "shape": tuple(first.shape[1:]),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {
            "dtype": "float32",
            "shape": (state_dim,),
            "names": [f"s{i}" for i in range(state_dim)],
        },
        "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
    }
    dataset = LeRobotDataset.create(
        repo_id=args.repo_id,
        fps=args.fps,
        features=features,
        root=args.out,
        robot_type="franka",
        use_videos=args.images == "video",
    )
    for index in indices:
        images, states, actions = data[f"images_{index}"], data[f"states_{index}"], data[f"actions_{index}"]
        task = str(data[f"task_{index}"])
        for step in range(len(actions)):
            dataset.add_frame(
                {
                    CAMERA: images[step],
                    "observation.state": states[step].astype(np.float32),
                    "action": actions[step].astype(np.float32),
                    "task": task,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    print(f"wrote {len(indices)} episodes to {args.out}")
    return 0


def read(args: argparse.Namespace) -> int:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(args.repo_id, root=args.dataset, video_backend="pyav")
    camera = args.camera or dataset.meta.camera_keys[0]
    out: dict[str, np.ndarray] = {}
    by_episode: dict[int, list[int]] = {}
    episode_column = dataset.hf_dataset["episode_index"]
    for row, episode in enumerate(episode_column):
        by_episode.setdefault(int(episode), []).append(row)
    for episode, rows in sorted(by_episode.items()):
        items = [dataset[row] for row in rows]
        frames = torch.stack([item[camera] for item in items])  # (T, C, H, W) float in [0, 1]
        out[f"images_{episode}"] = (
            (frames.permute(0, 2, 3, 1) * 255).round().clamp(0, 255).to(torch.uint8).numpy()
        )
        out[f"actions_{episode}"] = torch.stack([item["action"] for item in items]).numpy()
        if "observation.state" in items[0]:
            out[f"states_{episode}"] = torch.stack([item["observation.state"] for item in items]).numpy()
        out[f"task_{episode}"] = np.array(items[0]["task"])
        out[f"episode_index_{episode}"] = np.array(episode)
    np.savez(args.out, **out)
    print(
        f"read {len(by_episode)} episodes ({dataset.num_frames} frames, camera {camera}) from {args.dataset}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser("write")
    w.add_argument("episodes", type=Path)
    w.add_argument("out", type=Path)
    w.add_argument("--images", choices=("video", "image"), default="video")
    w.add_argument("--fps", type=int, default=10)
    w.add_argument("--repo-id", default="expres/lerobot-written")
    w.set_defaults(func=write)
    r = sub.add_parser("read")
    r.add_argument("dataset", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("--camera", default=None)
    r.add_argument("--repo-id", default="expres/exported")
    r.set_defaults(func=read)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
