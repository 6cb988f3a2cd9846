"""Closed-loop evaluation in the simulator, in process: receding horizon, success per task with a 95% CI.

Each query embeds the current camera frame and executes the first `execute_steps` actions of the chunk
before asking again (the probe found 4 of 8 works where 1 or 2 did not). Episodes run in worker
processes, one core each, every worker with its own copy of the policy.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CAMERA_SIZE = 224
DEFAULT_EVAL_SEED = 100_000  # pre-training uses seeds below this, so evaluation never sees its layouts


@dataclass(frozen=True)
class EvalJob:
    task: str
    domain: str  # preset name or path of a domain file
    seed: int
    # Keep the rollout: each query step's frame (at the encoder's input size) and state, and every
    # executed action, so that an episode can become training data as a robot's own would.
    record: bool = False


@dataclass(frozen=True)
class EvalSpec:
    checkpoint: str | None  # None: the shipped default
    adapter: str | None
    execute_steps: int | None  # None: the checkpoint's own setting


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return (max(0.0, centre - half), min(1.0, centre + half))


_worker_state: dict[str, Any] = {}


def _worker_init(spec: EvalSpec) -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from expres.services.policy.embedded import load_policy

    policy = load_policy(spec.checkpoint)
    if spec.adapter is not None:
        policy.load_adapter("eval", Path(spec.adapter))
        policy.set_adapter("eval")
    _worker_state["policy"] = policy
    _worker_state["execute_steps"] = spec.execute_steps or policy.execute_steps
    _worker_state["envs"] = {}


def _run_eval_job(job: EvalJob) -> dict[str, Any]:
    from expres.clients.runtime import receding_horizon
    from expres.clients.sim.rollout import make_env, run_episode

    policy = _worker_state["policy"]
    envs = _worker_state["envs"]
    key = (job.task, job.domain)
    if key not in envs:
        envs[key] = make_env(task=job.task, domain=job.domain, image_size=CAMERA_SIZE)
    queries = 0
    execute_steps = _worker_state["execute_steps"]
    recorded: dict[str, list[Any]] = {"frames": [], "states": []}

    def chunk_of(obs: dict[str, Any], info: dict[str, Any]) -> Any:
        nonlocal queries
        queries += 1
        if job.record:
            recorded["frames"].append(obs["image"])
            recorded["states"].append(obs["state"])
        return policy.infer(
            {"image": obs["image"], "instruction": info["instruction"], "state": obs["state"]}
        )

    started = time.perf_counter()
    episode = run_episode(envs[key], job.seed, policy=receding_horizon(chunk_of, execute_steps), record=False)
    result: dict[str, Any] = {
        "task": job.task,
        "seed": job.seed,
        "success": bool(episode.success),
        "steps": int(episode.steps),
        "queries": queries,
        "wall_s": time.perf_counter() - started,
    }
    if job.record:
        import torch

        from expres.services.policy.encoder import resize_images

        size = policy.checkpoint.config.encoder.image_size
        frames = resize_images(torch.from_numpy(np.stack(recorded["frames"])), size)
        result["rollout"] = {
            "instruction": envs[key].task.instruction,
            "frames": frames.permute(0, 2, 3, 1).contiguous().numpy(),  # (Q, S, S, 3) uint8
            "states": np.stack(recorded["states"]).astype(np.float32),
            "query_steps": [q * execute_steps for q in range(queries)],  # the receding horizon's
            "executed": np.stack(episode.executed).astype(np.float32),  # (T, 7)
        }
    return result


def evaluate(
    tasks: Sequence[str],
    domain: str,
    episodes: int,
    seed: int = DEFAULT_EVAL_SEED,
    checkpoint: Path | None = None,
    adapter: Path | None = None,
    execute_steps: int | None = None,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run `episodes` per task on seeds seed..seed+episodes-1 and summarise success per task."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    spec = EvalSpec(
        str(checkpoint) if checkpoint is not None else None,
        str(adapter) if adapter is not None else None,
        execute_steps,
    )
    jobs = [EvalJob(task, domain, seed + i) for task in tasks for i in range(episodes)]
    started = time.perf_counter()
    results = run_jobs(jobs, spec, workers, progress)
    return summarise(results, tasks, domain, seed, spec, time.perf_counter() - started)


def run_jobs(
    jobs: Sequence[EvalJob],
    spec: EvalSpec,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run each job's episode with `spec`'s policy (in `workers` processes); one result per job, in order."""
    results: list[dict[str, Any]] = []
    if workers <= 1:
        _worker_init(spec)
        for job in jobs:
            results.append(_run_eval_job(job))
            if progress:
                progress(len(results), len(jobs))
        return results
    context = multiprocessing.get_context("spawn")
    with context.Pool(min(workers, len(jobs)), initializer=_worker_init, initargs=(spec,)) as pool:
        for result in pool.imap(_run_eval_job, jobs):
            results.append(result)
            if progress:
                progress(len(results), len(jobs))
    return results


def summarise(
    results: Sequence[dict[str, Any]],
    tasks: Sequence[str],
    domain: str,
    seed: int,
    spec: EvalSpec,
    wall: float,
) -> dict[str, Any]:
    per_task: dict[str, Any] = {}
    for task in tasks:
        rows = [r for r in results if r["task"] == task]
        wins = sum(r["success"] for r in rows)
        low, high = wilson_interval(wins, len(rows))
        per_task[task] = {
            "successes": wins,
            "episodes": len(rows),
            "success_rate": wins / len(rows) if rows else 0.0,
            "ci95": [low, high],
            "mean_steps": float(np.mean([r["steps"] for r in rows])) if rows else 0.0,
        }
    total = sum(v["successes"] for v in per_task.values())
    count = sum(v["episodes"] for v in per_task.values())
    low, high = wilson_interval(total, count)
    # The shape of `expres sim rollout --json` ({"domain", "policy", "results": {task: ...}}), plus more.
    return {
        "domain": domain,
        "policy": "embedded",
        "results": per_task,
        "seed": seed,
        "checkpoint": spec.checkpoint or "default",
        "adapter": spec.adapter,
        "overall": {
            "successes": total,
            "episodes": count,
            "success_rate": total / count if count else 0.0,
            "ci95": [low, high],
        },
        "mean_task_success_rate": float(np.mean([v["success_rate"] for v in per_task.values()])),
        "episode_results": list(results),
        "wall_s": wall,
    }


def format_summary(summary: dict[str, Any]) -> str:
    lines = [
        f"domain {summary['domain']} | checkpoint {summary['checkpoint']} | adapter {summary['adapter'] or '-'}"
    ]
    for task, row in summary["results"].items():
        low, high = row["ci95"]
        lines.append(
            f"  {task:<24} {row['successes']:>3}/{row['episodes']:<3} {100 * row['success_rate']:5.1f}%"
            f"  [95% CI {100 * low:4.1f}-{100 * high:5.1f}]  mean steps {row['mean_steps']:.0f}"
        )
    overall = summary["overall"]
    low, high = overall["ci95"]
    lines.append(
        f"  {'all':<24} {overall['successes']:>3}/{overall['episodes']:<3} {100 * overall['success_rate']:5.1f}%"
        f"  [95% CI {100 * low:4.1f}-{100 * high:5.1f}]  ({summary['wall_s']:.0f} s)"
    )
    return "\n".join(lines)
