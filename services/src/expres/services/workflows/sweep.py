"""Which LoRA targets and learning rate suit the embedded default: a small, rerunnable measurement.

    expres lora-sweep --demos-per-task 6 --episodes 10 --out runs/adapt_sweep

Collects expert demonstrations in the deployment domain (seeds 200000+, disjoint from pre-training and
evaluation), embeds them with the frozen encoder, trains one fresh LoRA adapter per setting on those
embeddings alone (anchor-only batches, `naive` method: this isolates the adapter's capacity from the
retrieval and contrastive parts, which the trainer's ablations measure; `--replay` adds uniformly
sampled source successes to every batch), and evaluates every adapter
closed-loop on the deployment domain and on the source domain (forgetting).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

DEMO_SEED = 200_000


def demonstration_records(
    policy: Any, tasks: list[str], domain: str, per_task: int, workers: int
) -> list[Any]:
    from expres.services.workflows.pretrain.data import EpisodeJob, collect

    jobs = [EpisodeJob(task, domain, DEMO_SEED + i) for task in tasks for i in range(per_task)]
    config = policy.checkpoint.config
    return dataset_records(
        policy, collect(jobs, tasks, config.encoder.image_size, config.action.chunk_size, workers=workers)
    )


def dataset_records(policy: Any, data: Any) -> list[Any]:
    """Embed a FrameDataset's frames (already at encoder size, so `embed` resizes nothing) into records,
    each labelled with its episode's real outcome (a scripted expert can fail: its frames are failures,
    which behaviour cloning never imitates)."""
    from expres.services.policy.records import TrainingRecord

    embeddings = np.concatenate(
        [policy.embed(data.frames[i : i + 256].transpose(0, 2, 3, 1)) for i in range(0, len(data), 256)]
    )
    return [
        TrainingRecord(
            embedding=embeddings[i],
            instruction=data.instructions[data.task_index[i]],
            action_chunk=data.chunks[i],
            success=bool(data.episodes[int(data.episode_index[i])]["success"]),
            state=data.states[i],
        )
        for i in range(len(data))
    ]


def run(args: argparse.Namespace) -> int:
    """`expres lora-sweep` (its arguments: `expres.services.workflows.cli`)."""
    import torch

    torch.set_num_threads(1)
    from expres.clients.sim.tasks import task_names
    from expres.schemas.jobs import AdaptationMethod
    from expres.services.policy.adaptation import AdaptationConfig, adapt
    from expres.services.policy.embedded import load_policy
    from expres.services.policy.records import TrainingBatch
    from expres.services.workflows.evaluation import evaluate

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = Path(args.checkpoint) if args.checkpoint else None
    policy = load_policy(checkpoint)
    tasks = list(task_names())
    records = demonstration_records(policy, tasks, args.domain, args.demos_per_task, args.workers)
    method: AdaptationMethod = "naive"
    if args.replay:
        from expres.services.workflows.pretrain.data import FrameDataset

        source = FrameDataset.load(Path(args.replay))
        rng = np.random.default_rng(0)
        keep = rng.choice(len(source), size=min(args.replay_frames, len(source)), replace=False)
        source = FrameDataset(
            source.frames[keep],
            source.states[keep],
            source.chunks[keep],
            source.objects[keep],
            source.object_mask[keep],
            source.task_index[keep],
            source.episode_index[keep],
            source.tasks,
            source.instructions,
            source.episodes,
        )
        replay = dataset_records(policy, source)
        batches = [
            TrainingBatch(
                anchor=r, successes=[replay[j] for j in rng.choice(len(replay), args.replay_per_batch)]
            )
            for r in records
        ]
        method = "no_retrieval"
    else:
        batches = [TrainingBatch(anchor=r) for r in records]

    def measure(adapter: Path | None) -> dict[str, float]:
        row = {}
        for domain in (args.domain, "source"):
            summary = evaluate(
                tasks, domain, args.episodes, checkpoint=checkpoint, adapter=adapter, workers=args.workers
            )
            row[domain] = summary["overall"]["success_rate"]
            row[f"{domain}_per_task"] = {t: v["success_rate"] for t, v in summary["results"].items()}
        return row

    rows: list[dict[str, Any]] = [{"setting": "base", **measure(None)}]
    print(json.dumps(rows[-1]), file=sys.stderr)
    for lr, targets in itertools.product(args.learning_rates.split(","), args.targets.split(",")):
        config = AdaptationConfig(
            method=method,
            learning_rate=float(lr),
            epochs=args.epochs,
            target_modules=tuple(targets.split("+")),
        )
        name = f"lr{lr}-{targets}"
        result = adapt(policy, batches, config, output_dir=out / name)
        rows.append(
            {
                "setting": name,
                "final_loss": result.metrics["final_loss"],
                "adapt_wall_s": result.metrics["wall_time_s"],
                **measure(result.adapter_dir),
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr)
    report = {
        "method": method,
        "replay": args.replay,
        "domain": args.domain,
        "demonstrations": len(records),
        "episodes_per_task": args.episodes,
        "rows": rows,
    }
    (out / "sweep.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"{'setting':<28} {args.domain:>8} {'source':>8}")
    for row in rows:
        print(f"{row['setting']:<28} {100 * row[args.domain]:7.0f}% {100 * row['source']:7.0f}%")
    return 0
