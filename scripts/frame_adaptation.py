"""Adaptation on frames: does letting the encoder learn the site beat adapting the trunk alone?

The service adapts a LoRA on the trunk from stored embeddings of the frozen encoder, so whatever the
encoder's features lost under the site's shift stays lost. This research workflow measures how much
that costs, outside the services: from the same 12 expert demonstrations of `target` (the experiment's
own, from its seed plan), each variant below trains from the shipped checkpoint with the same optimiser,
schedule and budget, is saved as a checkpoint, and is evaluated in process on the seed plan's
in-distribution layouts (the ones `expres experiment --seed-plan P` evaluates), beside the base:

    lora              LoRA on the trunk, clean frames (the service's naive job, demonstrations only)
    lora+aug          the same on augmented frames (the pre-training's augmentations)
    encoder+lora+aug  the encoder fine-tuned as well (at --encoder-lr), augmented frames
    encoder+lora      the encoder fine-tuned as well, clean frames

    python scripts/frame_adaptation.py --plan validation --seeds 2 --eval-in 15 --out runs/frame-adapt

Tune on `--plan validation` only. Prints each variant's successes per experiment seed and its paired
difference from the base and from `lora`, with the standard error over the paired episodes.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from expres.clients.runner.config import TASKS, Split, domain_of
from expres.clients.runner.seeds import SeedPlan, demo_assignment
from expres.services.policy.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from expres.services.policy.encoder import to_unit_float
from expres.services.policy.trunk import bc_loss
from expres.services.workflows.evaluation import EvalJob, EvalSpec, run_jobs
from expres.services.workflows.pretrain.augment import AugmentConfig, augment
from expres.services.workflows.pretrain.data import EpisodeJob, collect
from expres.services.workflows.pretrain.train import PreparedData, prepare

VARIANTS: dict[str, dict[str, bool]] = {
    "lora": {"encoder": False, "augment": False},
    "lora+aug": {"encoder": False, "augment": True},
    "encoder+lora+aug": {"encoder": True, "augment": True},
    "encoder+lora": {"encoder": True, "augment": False},
}


def train_variant(
    checkpoint: Checkpoint, data: PreparedData, variant: str, args: argparse.Namespace, seed: int
) -> torch.nn.Module:
    """A copy of the checkpoint's model after `args.steps` optimiser steps of L_BC on the demonstrations."""
    from peft import LoraConfig, get_peft_model

    settings = VARIANTS[variant]
    model = copy.deepcopy(checkpoint.model).requires_grad_(False)
    defaults = checkpoint.adaptation_defaults
    lora = LoraConfig(
        r=args.lora_rank,
        lora_alpha=16,
        target_modules=list(defaults.get("target_modules", ("q_proj", "v_proj"))),
        init_lora_weights="gaussian",
    )
    torch.manual_seed(seed)
    trunk = get_peft_model(model.trunk, lora)
    groups = [{"params": [p for p in trunk.parameters() if p.requires_grad], "lr": args.lr}]
    if settings["encoder"]:
        model.encoder.requires_grad_(True)
        groups.append({"params": list(model.encoder.parameters()), "lr": args.encoder_lr})
    peaks = [group["lr"] for group in groups]
    optimizer = torch.optim.AdamW(groups, weight_decay=1e-4)
    parameters = [p for group in groups for p in group["params"]]
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    augmentation = AugmentConfig()
    n = len(data.dataset)
    for step in range(args.steps):
        scale = _schedule(step, args.steps, warmup=20)
        for group, peak in zip(optimizer.param_groups, peaks, strict=True):
            group["lr"] = peak * scale
        index = rng.integers(0, n, size=args.batch)
        pixels = to_unit_float(torch.from_numpy(data.dataset.frames[index]))
        if settings["augment"]:
            pixels = augment(pixels, augmentation, generator)
        with torch.set_grad_enabled(settings["encoder"]):
            embeddings = model.encoder(pixels)
        task = torch.from_numpy(data.dataset.task_index[index])
        logits, _ = trunk(embeddings, data.instruction_vectors[task], data.states[index], None)
        loss = bc_loss(logits, data.target_bins[index])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0, norm_type=math.inf)
        optimizer.step()
    model.trunk = trunk.merge_and_unload()
    return model.requires_grad_(False).eval()


def _schedule(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / (warmup + 1)
    return 0.5 * (1.0 + math.cos(math.pi * (step - warmup) / max(total - warmup, 1)))


def _paired(a: list[bool], b: list[bool]) -> tuple[float, float]:
    """Mean difference a - b in points and its standard error over the paired episodes."""
    d = np.asarray(a, float) - np.asarray(b, float)
    return 100 * float(d.mean()), 100 * float(d.std(ddof=1) / math.sqrt(len(d)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--plan", choices=("validation", "evaluation"), default="validation")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--demos", type=int, default=12)
    parser.add_argument("--eval-in", type=int, default=15, help="target episodes per task and seed")
    parser.add_argument("--eval-ood", type=int, default=0, help="paired OOD episodes per task and seed")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--encoder-lr", type=float, default=1e-4)
    parser.add_argument("--lora-rank", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"--variants: unknown {unknown}; choose from {sorted(VARIANTS)}")
    torch.set_num_threads(1)
    checkpoint = load_checkpoint(None)
    architecture = checkpoint.config
    tasks = list(TASKS)
    splits: list[tuple[Split, int]] = [("in_distribution", args.eval_in), ("ood", args.eval_ood)]
    splits = [(split, n) for split, n in splits if n > 0]
    names = ["base", *variants]
    # results[split][model][seed]: each evaluation episode's success, in the seed plan's layout order
    results: dict[str, dict[str, dict[int, list[bool]]]] = {s: {m: {} for m in names} for s, _ in splits}
    timings: dict[str, list[float]] = {name: [] for name in variants}
    for seed in range(args.seeds):
        plan = SeedPlan(seed, args.plan)
        demos = [
            EpisodeJob(tasks[t], "target", plan.target_demo(t, episode))
            for t, episode in demo_assignment(args.demos, len(tasks))
        ]
        dataset = collect(
            demos, tasks, architecture.encoder.image_size, architecture.action.chunk_size, args.workers
        )
        failed = [e["seed"] for e in dataset.episodes if not e["success"]]
        if failed:
            print(f"seed {seed}: the expert failed demonstrations {failed}; they are kept", file=sys.stderr)
        data = prepare(dataset, architecture, action_space=checkpoint.action_space)
        jobs = {
            split: [
                EvalJob(task, domain_of(task, split), plan.evaluation(split, t, episode))
                for t, task in enumerate(tasks)
                for episode in range(n)
            ]
            for split, n in splits
        }
        runs: list[tuple[str, EvalSpec]] = [("base", EvalSpec(None, None, None))]
        for variant in variants:
            started = time.perf_counter()
            model = train_variant(checkpoint, data, variant, args, seed)
            timings[variant].append(time.perf_counter() - started)
            directory = args.out / f"seed{seed}" / variant
            save_checkpoint(
                directory,
                model,
                checkpoint.action_space,
                {"status": f"frame adaptation {variant}", "seed": seed, "argv": sys.argv[1:]},
                execute_steps=checkpoint.execute_steps,
                state_layout=checkpoint.state_layout,
                adaptation_defaults=checkpoint.adaptation_defaults,
            )
            runs.append((variant, EvalSpec(str(directory), None, None)))
        for name, spec in runs:
            for split, _ in splits:
                outcome = run_jobs(jobs[split], spec, args.workers)
                results[split][name][seed] = [bool(r["success"]) for r in outcome]
                print(
                    f"seed {seed} {split:15s} {name:18s} {sum(results[split][name][seed])}/{len(outcome)}",
                    flush=True,
                )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(
        json.dumps({"argv": sys.argv[1:], "results": results, "train_s": timings}, indent=1) + "\n"
    )
    for split, n in splits:
        print(f"\n{args.plan} plan, {split}: {args.seeds} seeds x {len(tasks)} tasks x {n} episodes")
        print(
            f"{'variant':18s} {'per seed':>14s} {'total':>9s} {'- base':>14s} {'- lora':>14s} {'train s':>8s}"
        )
        for name in names:
            print(_row(results[split], name, args.seeds, timings.get(name)))
    return 0


def _row(results: dict[str, dict[int, list[bool]]], name: str, seeds: int, timing: list[float] | None) -> str:
    def every(model: str) -> list[bool]:
        return [s for seed in range(seeds) for s in results[model][seed]]

    row = f"{name:18s} {'/'.join(str(sum(results[name][s])) for s in range(seeds)):>14s}"
    row += f" {sum(every(name)):>4d}/{len(every(name)):<4d}"
    row += " {:+6.1f} ± {:4.1f}".format(*_paired(every(name), every("base"))) if name != "base" else " " * 15
    if "lora" in results and name not in ("base", "lora"):
        row += " {:+6.1f} ± {:4.1f}".format(*_paired(every(name), every("lora")))
    else:
        row += " " * 15
    if timing:
        row += f" {np.mean(timing):8.1f}"
    return row


if __name__ == "__main__":
    sys.exit(main())
