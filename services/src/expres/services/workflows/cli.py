"""`expres pretrain` and `expres eval` (argparse only at import)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from expres.services.common.serve import set_torch_threads

if TYPE_CHECKING:
    from expres.clients.cli import CommandTree


class _Bars:
    """One tqdm bar at a time, named by stage, on stderr so --json output stays clean.

    A stage interrupted by another (an evaluation halfway through training) gets a fresh bar that
    starts where it left off.
    """

    def __init__(self) -> None:
        from tqdm import tqdm

        self._tqdm = tqdm
        self._stage: str | None = None
        self._bar: Any = None

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage != self._stage or self._bar is None:
            if self._bar is not None:
                self._bar.close()
            self._stage = stage
            self._bar = self._tqdm(total=total, initial=done, desc=stage, file=sys.stderr, dynamic_ncols=True)
        self._bar.update(done - self._bar.n)
        if done >= total:
            self._bar.close()
            self._bar = None


def _pretrain(args: argparse.Namespace) -> int:
    set_torch_threads(args.threads)
    from expres.services.workflows.pretrain.config import PretrainConfig, tiny_pretrain_config
    from expres.services.workflows.pretrain.train import Pretrainer

    overrides = {
        name: value
        for name, value in {
            "steps": args.steps,
            "frozen_steps": args.frozen_steps,
            "clean_episodes_per_task": args.clean_episodes,
            "noisy_episodes_per_task": args.noisy_episodes,
            "dagger_rounds": args.dagger_rounds,
            "dagger_episodes_per_task": args.dagger_episodes,
            "dagger_minutes": args.dagger_minutes,
            "learning_rate": args.learning_rate,
            "eval_episodes": args.eval_episodes,
            "stage_a_minutes": args.stage_a_minutes,
            "stage_b_minutes": args.stage_b_minutes,
            "workers": args.workers,
            "max_minutes": args.max_minutes,
            "seed": args.seed,
            "tasks": tuple(args.tasks.split(",")) if args.tasks else None,
        }.items()
        if value is not None
    }
    if args.camera_jitter_m is not None or args.camera_jitter_deg is not None:
        from expres.clients.sim.domains import CameraRandomization

        default = PretrainConfig().camera
        overrides["camera"] = CameraRandomization(
            default.position_m if args.camera_jitter_m is None else args.camera_jitter_m,
            default.angle_deg if args.camera_jitter_deg is None else args.camera_jitter_deg,
        )
    config = tiny_pretrain_config(**overrides) if args.tiny else PretrainConfig(**overrides)
    demonstrations = Path(args.demonstrations) if args.demonstrations else None
    init = Path(args.init) if args.init else None
    report = Pretrainer(config, Path(args.out), progress=_Bars()).run(demonstrations, init)
    best = report["best"]
    print(
        f"checkpoint: {report['checkpoint']} (from {best['label']}, {100 * best['success_rate']:.0f}% source success "
        f"at {config.eval_episodes} episodes/task)"
    )
    print(f"report: {Path(args.out) / 'report.md'}  wall time {report['wall_time_s'] / 60:.1f} min")
    for note in report["notes"]:
        print(f"note: {note}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    set_torch_threads(args.threads)
    from expres.clients.sim.tasks import task_names
    from expres.services.workflows.evaluation import evaluate, format_summary

    known = list(task_names())
    tasks = known if args.task == "all" else [args.task]
    if tasks[0] not in known:
        print(f"error: --task must be 'all' or one of {known}, got {args.task!r}", file=sys.stderr)
        return 2
    bars = _Bars()
    summary = evaluate(
        tasks,
        args.domain,
        args.episodes,
        seed=args.seed,
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
        adapter=Path(args.adapter) if args.adapter else None,
        execute_steps=args.execute_steps,
        workers=args.workers,
        progress=lambda done, total: bars("eval", done, total),
    )
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _lora_sweep(args: argparse.Namespace) -> int:
    from expres.services.workflows.sweep import run

    return run(args)


def register(tree: CommandTree) -> None:
    sweep = tree.command(
        "lora-sweep",
        "which LoRA targets and learning rate suit the embedded default: fresh adapters on expert "
        "demonstrations, each evaluated closed-loop in the deployment and the source domain",
        _lora_sweep,
    )
    sweep.add_argument("--checkpoint", help="base checkpoint (default: the shipped one)")
    sweep.add_argument("--domain", default="target")
    sweep.add_argument("--demos-per-task", type=int, default=6)
    sweep.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task and domain")
    sweep.add_argument("--learning-rates", default="2e-5,1e-3")
    sweep.add_argument(
        "--targets", default="q_proj+v_proj,embed_proj", help="comma-separated; '+' joins modules"
    )
    sweep.add_argument("--epochs", type=int, default=2)
    sweep.add_argument("--workers", type=int, default=2)
    sweep.add_argument(
        "--replay",
        help="demonstrations.npz of the source domain: each batch then adds --replay-per-batch uniformly "
        "sampled source successes (replay without retrieval, the paper's -R), so L_BC guards the old skill",
    )
    sweep.add_argument("--replay-per-batch", type=int, default=3)
    sweep.add_argument("--replay-frames", type=int, default=3000, help="source frames embedded for replay")
    sweep.add_argument("--out", required=True)
    pretrain = tree.command("pretrain", "pre-train the embedded VLA on simulator demonstrations", _pretrain)
    pretrain.add_argument(
        "--out", required=True, help="output directory (checkpoint/, report.md, PNGs, data)"
    )
    pretrain.add_argument(
        "--tiny", action="store_true", help="a tiny configuration that runs in about a minute"
    )
    pretrain.add_argument("--tasks", help="comma-separated task names (default: all)")
    pretrain.add_argument("--steps", type=int, help="stage-A (end-to-end) optimiser steps")
    pretrain.add_argument("--frozen-steps", type=int, help="stage-B (frozen encoder) optimiser steps")
    pretrain.add_argument("--clean-episodes", type=int, help="clean expert episodes per task")
    pretrain.add_argument("--noisy-episodes", type=int, help="noise-injected (DART) expert episodes per task")
    pretrain.add_argument(
        "--dagger-rounds", type=int, help="rounds of policy rollouts labelled by the expert"
    )
    pretrain.add_argument("--dagger-episodes", type=int, help="policy-driven episodes per task and round")
    pretrain.add_argument(
        "--dagger-minutes", type=float, help="wall-time budget of each DAgger round's training"
    )
    pretrain.add_argument("--learning-rate", type=float, help="peak learning rate of the end-to-end stages")
    pretrain.add_argument(
        "--camera-jitter-m",
        type=float,
        help="per-episode camera position jitter, +- metres per axis (0: off)",
    )
    pretrain.add_argument(
        "--camera-jitter-deg", type=float, help="per-episode camera pan/tilt/roll jitter, +- degrees (0: off)"
    )
    pretrain.add_argument(
        "--init", help="start from this checkpoint (weights and statistics) instead of scratch"
    )
    pretrain.add_argument("--eval-episodes", type=int, help="episodes per task at each evaluation point")
    pretrain.add_argument(
        "--stage-a-minutes", type=float, help="wall-time budget of stage A (cosine over it)"
    )
    pretrain.add_argument("--stage-b-minutes", type=float, help="wall-time budget of stage B")
    pretrain.add_argument("--workers", type=int, help="simulator worker processes (default 2)")
    pretrain.add_argument("--max-minutes", type=float, help="stop training loops past this wall time")
    pretrain.add_argument("--seed", type=int)
    pretrain.add_argument(
        "--demonstrations", help="reuse a demonstrations.npz written by an earlier run instead of collecting"
    )
    # One thread: on the shared 2-core machine a 2-thread step measured 8x slower (threads wait on each
    # other while the other core is busy); the simulator workers use one core each anyway.
    pretrain.add_argument("--threads", type=int, default=1, help="torch threads for training")

    ev = tree.command("eval", "closed-loop success of a checkpoint (+ adapter) in the simulator", _eval)
    ev.add_argument("--checkpoint", help="checkpoint directory (default: the shipped one)")
    ev.add_argument("--adapter", help="PEFT adapter directory to activate on top of the checkpoint")
    ev.add_argument("--task", default="all", help="task name or 'all'")
    ev.add_argument("--domain", default="source", help="domain preset name or domain file")
    ev.add_argument("--episodes", type=int, default=30, help="episodes per task")
    ev.add_argument(
        "--seed", type=int, default=100_000, help="first layout seed (pre-training uses seeds below 100000)"
    )
    ev.add_argument(
        "--execute-steps", type=int, help="actions executed per query (default: the checkpoint's)"
    )
    ev.add_argument("--workers", type=int, default=2, help="simulator worker processes")
    ev.add_argument("--threads", type=int, default=None, help="torch threads in this process")
    ev.add_argument("--json", action="store_true", help="print the summary as JSON")
