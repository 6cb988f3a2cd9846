"""Adaptation on frames: does letting the encoder learn the site beat adapting the trunk alone?

A LoRA on the trunk from stored embeddings of a frozen encoder keeps whatever the encoder's features
lost under the site's shift (the services' `encoder_lr` now lets the encoder learn too). This research
workflow measures how much that costs, outside the services: from the same 12 expert demonstrations of `target` (the experiment's
own, from its seed plan), each variant below is one `adapt` job of the policy core on those
demonstrations alone (method `naive`, the checkpoint's tuned settings: one anchor per batch, 8 per
optimiser step, 300 steps), and is evaluated in process (`expres eval --adapter`'s path) on the seed
plan's layouts (the ones `expres experiment --seed-plan P` evaluates), beside the base:

    lora            LoRA on the trunk from the frozen encoder's embeddings (the service's job)
    encoder         the same, the encoder learning too (`EncoderTraining`, --encoder-lr), augmented frames
    encoder-noaug   the encoder learning too, the frames as recorded

    python scripts/frame_adaptation.py --plan validation --seeds 2 --eval-in 15 --out runs/frame-adapt

`--online K` runs the loop instead, per variant: each round, `--attempts` episodes per task by the policy
that serves (the base in round 1, on the seed plan's attempt layouts), the successes kept as training
data the way the services store a robot's (each query step, its frame and the actions executed from
there), then a fresh adaptation on the demonstrations plus every success so far, which serves next,
and the same in-distribution layouts evaluated after every round. Every adaptation is promoted, so the
curve shows what later adaptations add, without a canary's noise.

Tune on `--plan validation` only. Prints each variant's successes per experiment seed and its paired
difference from the base and from `lora`, with the standard error over the paired episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from expres.clients.runner.config import TASKS, Split, domain_of
from expres.clients.runner.seeds import SeedPlan, demo_assignment
from expres.services.policy.adaptation import AdaptationConfig, EncoderTraining, adapt
from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from expres.services.policy.records import TrainingBatch, TrainingRecord
from expres.services.workflows.evaluation import EvalJob, EvalSpec, run_jobs
from expres.services.workflows.pretrain.data import EpisodeJob, FrameDataset, chunk_labels, collect

VARIANTS = ("lora", "encoder", "encoder-noaug")


def demonstration_batches(policy: EmbeddedPolicy, dataset: FrameDataset) -> list[TrainingBatch]:
    """One batch per demonstration frame (anchor only, as `naive` trains), each carrying its frame."""
    frames = np.ascontiguousarray(dataset.frames.transpose(0, 2, 3, 1))  # (N, S, S, 3), like a camera's
    embeddings = np.concatenate([policy.embed(frames[i : i + 256]) for i in range(0, len(frames), 256)])
    return [
        TrainingBatch(
            TrainingRecord(
                embedding=embeddings[i],
                instruction=dataset.instructions[int(dataset.task_index[i])],
                action_chunk=dataset.chunks[i],
                success=True,
                state=dataset.states[i],
                demonstration=True,
                frame=frames[i],
            )
        )
        for i in range(len(frames))
    ]


def robot_batches(policy: EmbeddedPolicy, outcomes: list[dict[str, Any]]) -> list[TrainingBatch]:
    """The successful attempts' query steps as anchors: frame, state and the executed actions from there."""
    batches = []
    for outcome in outcomes:
        if not outcome["success"]:
            continue
        rollout = outcome["rollout"]
        chunks = chunk_labels(rollout["executed"], policy.chunk_size)
        embeddings = policy.embed(rollout["frames"])
        for q, step in enumerate(rollout["query_steps"]):
            record = TrainingRecord(
                embedding=embeddings[q],
                instruction=rollout["instruction"],
                action_chunk=chunks[step],
                success=True,
                state=rollout["states"][q],
                frame=rollout["frames"][q],
            )
            batches.append(TrainingBatch(record))
    return batches


def online_loop(
    policy: EmbeddedPolicy,
    variant: str,
    demonstrations: list[TrainingBatch],
    plan: SeedPlan,
    fixed: list[EvalJob],
    base_fixed: list[bool],
    args: argparse.Namespace,
    seed: int,
) -> dict[str, list[Any]]:
    """One variant's loop on one seed: fixed-layout successes per round (0: the base), attempts' successes."""
    tasks = list(TASKS)
    curve, attempts_won, robot = [base_fixed], [], []
    serving: str | None = None
    for round_index in range(1, args.online + 1):
        attempts = [
            EvalJob(task, "target", plan.attempt(t, (round_index - 1) * args.attempts + i), record=True)
            for t, task in enumerate(tasks)
            for i in range(args.attempts)
        ]
        outcomes = run_jobs(attempts, EvalSpec(None, serving, None), args.workers)
        attempts_won.append(sum(o["success"] for o in outcomes))
        robot += robot_batches(policy, outcomes)
        result = adapt(
            policy,
            demonstrations + robot,
            job_config(policy, args, seed),
            output_dir=args.out / f"seed{seed}" / variant / f"round{round_index}",
            encoder=encoder_training(variant, args.encoder_lr),
        )
        serving = str(result.adapter_dir)
        curve.append(
            [bool(r["success"]) for r in run_jobs(fixed, EvalSpec(None, serving, None), args.workers)]
        )
        print(
            f"seed {seed} {variant:14s} round {round_index}: attempts {attempts_won[-1]}/{len(attempts)}, "
            f"fixed {sum(curve[-1])}/{len(fixed)}, {len(robot)} robot anchors",
            flush=True,
        )
    return {"fixed": curve, "attempts": attempts_won}


def job_config(policy: EmbeddedPolicy, args: argparse.Namespace, seed: int) -> AdaptationConfig:
    """`naive` with the checkpoint's tuned adaptation settings (those that are the core's)."""
    fields = {f.name for f in dataclasses.fields(AdaptationConfig)}
    tuned = {k: v for k, v in policy.adaptation_defaults.items() if k in fields}
    if args.steps is not None:
        tuned["steps"] = args.steps
    tuned["demo_weight"] = args.demo_weight
    return AdaptationConfig(method="naive", seed=seed).with_overrides(tuned)


def encoder_training(variant: str, learning_rate: float) -> EncoderTraining | None:
    if variant == "lora":
        return None
    if variant == "encoder":
        return EncoderTraining(learning_rate)
    return EncoderTraining(learning_rate, augmentation=None)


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
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the checkpoint's)")
    parser.add_argument("--encoder-lr", type=float, default=1e-4)
    parser.add_argument(
        "--demo-weight", type=float, default=1.0, help="a demonstration's weight against a robot's success"
    )
    parser.add_argument("--online", type=int, default=0, help="rounds of the loop (0: one adaptation)")
    parser.add_argument("--attempts", type=int, default=6, help="attempts per task and round (--online)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"--variants: unknown {unknown}; choose from {sorted(VARIANTS)}")
    torch.set_num_threads(1)
    policy = load_policy(None)
    architecture = policy.checkpoint.config
    tasks = list(TASKS)
    splits: list[tuple[Split, int]] = [("in_distribution", args.eval_in), ("ood", args.eval_ood)]
    splits = [(split, n) for split, n in splits if n > 0]
    names = ["base", *variants]
    # results[split][model][seed]: each evaluation episode's success, in the seed plan's layout order
    results: dict[str, dict[str, dict[int, list[bool]]]] = {s: {m: {} for m in names} for s, _ in splits}
    timings: dict[str, list[float]] = {name: [] for name in variants}
    loops: dict[str, dict[int, dict[str, list[Any]]]] = {}  # --online: variant -> seed -> curves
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
        batches = demonstration_batches(policy, dataset)
        jobs = {
            split: [
                EvalJob(task, domain_of(task, split), plan.evaluation(split, t, episode))
                for t, task in enumerate(tasks)
                for episode in range(n)
            ]
            for split, n in splits
        }
        if args.online:
            base = [bool(r["success"]) for r in run_jobs(jobs["in_distribution"], EvalSpec(None, None, None))]
            for variant in variants:
                loops.setdefault(variant, {})[seed] = online_loop(
                    policy, variant, batches, plan, jobs["in_distribution"], base, args, seed
                )
            continue
        runs: list[tuple[str, EvalSpec]] = [("base", EvalSpec(None, None, None))]
        for variant in variants:
            started = time.perf_counter()
            result = adapt(
                policy,
                batches,
                job_config(policy, args, seed),
                output_dir=args.out / f"seed{seed}" / variant,
                encoder=encoder_training(variant, args.encoder_lr),
            )
            timings[variant].append(time.perf_counter() - started)
            runs.append((variant, EvalSpec(None, str(result.adapter_dir), None)))
        for name, spec in runs:
            for split, _ in splits:
                outcome = run_jobs(jobs[split], spec, args.workers)
                results[split][name][seed] = [bool(r["success"]) for r in outcome]
                print(
                    f"seed {seed} {split:15s} {name:18s} {sum(results[split][name][seed])}/{len(outcome)}",
                    flush=True,
                )
    args.out.mkdir(parents=True, exist_ok=True)
    if args.online:
        (args.out / "results.json").write_text(json.dumps({"argv": sys.argv[1:], "online": loops}) + "\n")
        print(f"\n{args.plan} plan, online: fixed-layout successes per round (0: base), summed over seeds")
        for variant, per_seed in loops.items():
            rounds = range(args.online + 1)
            fixed = [sum(sum(per_seed[s]["fixed"][r]) for s in per_seed) for r in rounds]
            last = [x for s in per_seed for x in per_seed[s]["fixed"][-1]]
            first = [x for s in per_seed for x in per_seed[s]["fixed"][1]]
            print(
                f"{variant:14s} "
                + " ".join(f"{n:4d}" for n in fixed)
                + f"  of {len(last)}; last - first round {{:+.1f}} ± {{:.1f}}".format(*_paired(last, first))
            )
        return 0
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
