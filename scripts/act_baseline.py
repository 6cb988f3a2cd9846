"""What a user would pick instead: LeRobot's ACT trained on the same demonstrations as the adapted VLA,
evaluated on the same layouts of the simulator (docs/results.md "ACT from the same data").

Three steps, each a subcommand; `data` runs in the project's venv, `train` and `eval` in the interop
venv (scripts/interop_env.sh: LeRobot 0.4.4 with its own torch, and the project's simulator):

    .venv/bin/python scripts/act_baseline.py data runs/act/data --seed 0
    $INTEROP scripts/act_baseline.py train runs/act/data runs/act/train --steps 6000
    $INTEROP scripts/act_baseline.py eval runs/act/train runs/act/eval.json --seed 0

`data` exports, as a LeRobotDataset v3, the demonstrations experiment seed SEED of the evaluation plan
posts (`expres experiment`): 4 source demonstrations per task and the 12 `target` ones, the same seeds
and retries. `train` runs LeRobot's own `lerobot-train` (ACT, CPU, no pretrained backbone: nothing is
downloaded). `eval` runs the trained policy in the simulator on the seed's evaluation layouts
(in-distribution `target`, the paired OOD variants and `source`), through the adapter below: the camera frame and the state in
LeRobot's feature names, one 7-D action out per step.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

IMAGE_SIZE = 96  # rendered for ACT directly (the VLA gets 224 and resizes to its 80)
CAMERA = "observation.images.front"
SPLITS = ("in_distribution", "ood", "source")


def _data(args: argparse.Namespace) -> int:
    from expres.clients.data.transfer import CAMERA_KEY, rollout_writer
    from expres.clients.runner.config import FULL_COUNTS, TASKS
    from expres.clients.runner.rollouts import DEMO_RETRIES, RETRY_STRIDE
    from expres.clients.runner.seeds import SeedPlan, demo_assignment
    from expres.clients.sim import make_env, run_expert_episode

    plan = SeedPlan(args.seed, "evaluation")
    wanted: list[tuple[str, str, int]] = []
    for task_index, task in enumerate(TASKS):
        for episode in range(FULL_COUNTS.source_demos_per_task):
            wanted.append((task, "source", plan.source_demo(task_index, episode)))
    for task_index, episode in demo_assignment(FULL_COUNTS.target_demos, len(TASKS)):
        wanted.append((TASKS[task_index], "target", plan.target_demo(task_index, episode)))
    writer = rollout_writer(args.out, IMAGE_SIZE, images="video")
    for task, domain, first_seed in wanted:
        env = make_env(task=task, domain=domain, image_size=IMAGE_SIZE)
        try:
            for attempt in range(DEMO_RETRIES):
                seed = first_seed + attempt * RETRY_STRIDE
                demo = run_expert_episode(task, domain, seed, image_size=IMAGE_SIZE, env=env)
                if demo["success"]:
                    break
        finally:
            env.close()
        if not demo["success"]:
            print(
                f"{task} {domain} {first_seed}: the expert failed every retry; left out (as the runner does)"
            )
            continue
        steps = len(demo["actions"])
        writer.add_episode(
            {CAMERA_KEY: demo["images"][:steps]},
            demo["actions"],
            demo["instruction"],
            states=demo["states"][:steps],
            success=True,
            expres_task=task,
            domain=domain,
            env_seed=seed,
            policy="expert",
        )
    writer.finish()
    print(f"wrote {len(writer)} demonstrations to {args.out}")
    return 0


def _train(args: argparse.Namespace) -> int:
    lerobot_train = Path(sys.executable).with_name("lerobot-train")
    command = [
        str(lerobot_train),
        "--dataset.repo_id=expres/act-baseline",
        f"--dataset.root={Path(args.data).resolve()}",
        "--dataset.video_backend=pyav",
        "--policy.type=act",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.pretrained_backbone_weights=null",  # ImageNet weights would be a download
        f"--policy.chunk_size={args.chunk_size}",
        f"--policy.n_action_steps={args.n_action_steps}",
        f"--steps={args.steps}",
        f"--batch_size={args.batch_size}",
        "--num_workers=0",
        f"--save_freq={args.steps}",
        "--eval_freq=0",
        "--log_freq=200",
        "--wandb.enable=false",
        f"--seed={args.seed}",
        f"--output_dir={Path(args.out).resolve()}",
    ]
    print(" ".join(command), flush=True)
    started = time.perf_counter()
    done = subprocess.run(command, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    print(f"training took {time.perf_counter() - started:.0f} s")
    return done.returncode


class ActAdapter:
    """LeRobot's ACT behind the simulator's policy signature: (obs, info) -> one 7-D action."""

    def __init__(self, checkpoint: Path) -> None:
        import torch
        from lerobot.policies.act.modeling_act import ACTPolicy
        from lerobot.policies.factory import make_pre_post_processors

        self.torch = torch
        self.policy = ACTPolicy.from_pretrained(str(checkpoint))
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(self.policy.config, pretrained_path=str(checkpoint))

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        torch = self.torch
        image = torch.from_numpy(np.ascontiguousarray(obs["image"])).permute(2, 0, 1).float() / 255.0
        batch = {
            CAMERA: image,
            "observation.state": torch.from_numpy(np.asarray(obs["state"], dtype=np.float32)),
            "task": info.get("instruction", ""),
        }
        with torch.inference_mode():
            action = self.policy.select_action(self.pre(batch))
            action = self.post(action)
        return np.asarray(action, dtype=np.float32).reshape(-1)[:7]


def _eval(args: argparse.Namespace) -> int:
    from expres.clients.runner.config import TASKS, domain_of
    from expres.clients.runner.seeds import SeedPlan
    from expres.clients.sim import make_env
    from expres.clients.sim.rollout import run_episode

    checkpoint = Path(args.train) / "checkpoints" / "last" / "pretrained_model"
    act = ActAdapter(checkpoint)
    plan = SeedPlan(args.seed, "evaluation")
    counts = {"in_distribution": args.eval_in, "ood": args.eval_ood, "source": args.eval_source}
    rows: list[dict[str, Any]] = []
    for split in SPLITS:
        for task_index, task in enumerate(TASKS):
            domain = domain_of(task, split)  # type: ignore[arg-type]
            env = make_env(task=task, domain=domain, image_size=IMAGE_SIZE)
            try:
                for episode in range(min(counts[split], args.max_per_task or counts[split])):
                    env_seed = plan.evaluation(split, task_index, episode)  # type: ignore[arg-type]
                    act.reset()
                    result = run_episode(env, env_seed, act, record=False)
                    rows.append(
                        {
                            "split": split,
                            "task": task,
                            "domain": domain,
                            "env_seed": env_seed,
                            "success": bool(result.success),
                        }
                    )
            finally:
                env.close()
            done = [r for r in rows if r["split"] == split and r["task"] == task]
            print(f"{split:16} {task:22} {sum(r['success'] for r in done)}/{len(done)}", flush=True)
    summary = {
        split: {
            "successes": sum(r["success"] for r in rows if r["split"] == split),
            "episodes": sum(1 for r in rows if r["split"] == split),
        }
        for split in SPLITS
    }
    Path(args.out).write_text(
        json.dumps({"seed": args.seed, "summary": summary, "episodes": rows}, indent=1) + "\n"
    )
    print(json.dumps(summary))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="step", required=True)
    data = sub.add_parser("data")
    data.add_argument("out", type=Path)
    data.add_argument("--seed", type=int, default=0, help="the experiment seed (evaluation plan)")
    data.set_defaults(func=_data)
    train = sub.add_parser("train")
    train.add_argument("data", type=Path)
    train.add_argument("out", type=Path)
    train.add_argument("--steps", type=int, default=6000)
    train.add_argument("--batch-size", type=int, default=8)
    train.add_argument("--chunk-size", type=int, default=20)
    train.add_argument("--n-action-steps", type=int, default=4, help="the VLA's receding horizon")
    train.add_argument("--seed", type=int, default=0)
    train.set_defaults(func=_train)
    evaluate = sub.add_parser("eval")
    evaluate.add_argument("train", type=Path)
    evaluate.add_argument("out", type=Path)
    evaluate.add_argument("--seed", type=int, default=0)
    # The headline run's counts (docs/results.md: --eval-in 20 --eval-ood 10 --eval-source 10):
    # the first N layouts of each split are the same layouts.
    evaluate.add_argument("--eval-in", type=int, default=20)
    evaluate.add_argument("--eval-ood", type=int, default=10)
    evaluate.add_argument("--eval-source", type=int, default=10)
    evaluate.add_argument("--max-per-task", type=int, default=None, help="a smoke test: fewer episodes")
    evaluate.set_defaults(func=_eval)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
