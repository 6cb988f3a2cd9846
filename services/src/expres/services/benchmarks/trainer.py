"""`expres bench adapt`: one adaptation end to end, queued to activated, on the three services as
child processes (the shipped checkpoint by default): 12 demonstrations (and a few failed policy
episodes, so THCL has negatives) are posted, a job is queued through `POST /v1/adaptations`, and the
clock stops when `/v1/act` answers with the new adapter. Service start-up is not counted.
"""

from __future__ import annotations

import argparse
import base64
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from expres.clients.supervisor import LocalStack
from expres.schemas.defaults import EXECUTE_STEPS
from expres.services.inference.images import encode_png

INSTRUCTION = "put the red cube in the bowl"


def random_frame(rng: np.random.Generator) -> str:
    """A 224 x 224 noise frame as base64 PNG."""
    return base64.b64encode(encode_png(rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8))).decode()


def random_actions(rng: np.random.Generator, count: int) -> list[list[float]]:
    rows = rng.uniform(-0.02, 0.02, size=(count, 7))
    rows[:, 6] = np.where(np.arange(count) < count // 2, 1.0, -1.0)
    return rows.round(5).tolist()


def post_adaptation_data(api: httpx.Client, demonstrations: int, failures: int, frames: int) -> None:
    """Demonstrations and failed policy episodes of noise frames: what one adaptation job trains on."""
    rng = np.random.default_rng(0)
    steps = [i * EXECUTE_STEPS for i in range(frames)]
    for index in range(demonstrations):
        demo = {
            "instruction": INSTRUCTION,
            "task": "cube_in_bowl",
            "frames": [random_frame(rng) for _ in steps],
            "step_indices": steps,
            "actions": random_actions(rng, frames * EXECUTE_STEPS),
            "episode_id": f"bench-demo-{index}",
        }
        api.post("/v1/demonstrations", json=demo).raise_for_status()
    for index in range(failures):
        episode = f"bench-fail-{index}"
        for step in steps:
            body = {
                "instruction": INSTRUCTION,
                "image": random_frame(rng),
                "episode_id": episode,
                "step_index": step,
            }
            api.post("/v1/act", json=body).raise_for_status()
        outcome = {
            "success": False,
            "executed_actions": random_actions(rng, frames * EXECUTE_STEPS),
            "task": "cube_in_bowl",
        }
        api.post(f"/v1/episodes/{episode}/outcome", json=outcome).raise_for_status()


def _serving(api: httpx.Client, probe: dict[str, Any]) -> str | None:
    answer = api.post("/v1/act", json=probe)
    answer.raise_for_status()
    adapter_id: str | None = answer.json()["adapter_id"]
    return adapter_id


def run_benchmark(args: argparse.Namespace) -> int:
    overrides = {name: json.loads(value) for name, value in (item.split("=", 1) for item in args.override)}
    env = {
        "EXPRES_ADAPTER_POLL_S": "0.2",
        "EXPRES_AUTO_ADAPT": "false",
        # Activated as soon as its gate passes, so that "activated" is when it serves every query; under
        # a canary (the default) it starts serving half the site's episodes at that moment instead.
        "EXPRES_CANARY": "false",
        "EXPRES_POLL_S": "0.2",
        "EXPRES_HEARTBEAT_S": "1",
    }
    if args.checkpoint:
        env["EXPRES_CHECKPOINT"] = args.checkpoint
    with (
        tempfile.TemporaryDirectory(prefix="expres-bench-adapt-") as root,
        LocalStack(Path(root), env) as stack,
    ):
        stack.memory.start(wait_for="/readyz")
        inference = stack.service("inference").start(wait_for="/readyz")
        stack.service("trainer").start(wait_for="/readyz")
        with httpx.Client(base_url=inference.url, timeout=120) as api:
            posted = time.perf_counter()
            post_adaptation_data(api, args.demonstrations, args.failures, args.frames)
            ingest_s = time.perf_counter() - posted
            probe = {"instruction": INSTRUCTION, "image": random_frame(np.random.default_rng(1))}
            queued = time.perf_counter()
            job = api.post("/v1/adaptations", json={"method": args.method, "overrides": overrides})
            job.raise_for_status()
            job_id = job.json()["id"]
            deadline = queued + args.timeout
            state: dict[str, Any] = job.json()
            while (
                state["state"] not in ("succeeded", "failed", "cancelled") and time.perf_counter() < deadline
            ):
                time.sleep(0.1)
                state = api.get(f"/v1/adaptations/{job_id}").json()
            finished = time.perf_counter()
            activated = None
            if state["state"] == "succeeded" and state["gate"] and state["gate"]["passed"]:
                while time.perf_counter() < deadline:
                    if _serving(api, probe) == state["adapter_id"]:
                        activated = time.perf_counter()
                        break
                    time.sleep(0.05)
    metrics = state.get("metrics", {})
    figures = {
        "method": args.method,
        "demonstrations": args.demonstrations,
        "failed_episodes": args.failures,
        "frames_per_episode": args.frames,
        "state": state["state"],
        "error": state.get("error"),
        "ingest_s": ingest_s,
        "queued_to_finished_s": finished - queued,
        "queued_to_activated_s": None if activated is None else activated - queued,
        "training_wall_s": metrics.get("wall_time_s"),
        "job_wall_s": metrics.get("total_wall_time_s"),
        "batches": metrics.get("batches"),
        "optimizer_steps": metrics.get("optimizer_steps"),
        "triplet_fraction": metrics.get("triplet_fraction"),
        "final_loss": metrics.get("final_loss"),
        "gate": state.get("gate"),
        "target_s": 60.0,
    }
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0 if activated is not None else 1
    print(
        f"{args.method} adaptation on {args.demonstrations} demonstrations + {args.failures} failed episodes "
        f"({args.frames} frames each): {state['state']}"
    )
    print(f"  ingest (POST demonstrations/outcomes)  {ingest_s:8.2f} s   (not counted)")
    print(f"  queued -> job finished                 {figures['queued_to_finished_s']:8.2f} s")
    print(
        f"    of which training (Algorithm 1)      {figures['training_wall_s'] or 0:8.2f} s   "
        f"({figures['batches']} batches, {figures['optimizer_steps']} optimizer steps)"
    )
    shown = "not activated" if activated is None else f"{figures['queued_to_activated_s']:8.2f} s"
    print(f"  queued -> activated (serving)          {shown}   (target <= 60 s)")
    if state.get("gate"):
        print(f"  gate: {state['gate']['reason']}")
    if state.get("error"):
        print(f"  error: {state['error'].splitlines()[0]}")
    return 0 if activated is not None else 1
