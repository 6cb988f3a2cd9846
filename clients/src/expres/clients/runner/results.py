"""results.json from the ledger: flat lists the report writer aggregates (see `expres.clients.runner.stats`)."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

from expres.clients.runner.config import (
    ONLINE_STEERED_EVAL,
    OOD_DOMAIN,
    SOURCE_DOMAIN,
    TARGET_DOMAIN,
    ExperimentConfig,
)
from expres.clients.runner.ledger import Ledger
from expres.clients.runner.seeds import OFFSETS, SEED_STRIDE, SPLIT_STRIDE, TASK_STRIDE


def machine() -> dict[str, Any]:
    cpu = platform.processor() or "unknown CPU"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": cpu,
        "cores": cores,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "description": f"{cores} cores of {cpu}, no GPU used, {platform.system()} {platform.release()}",
    }


def seed_plan_doc() -> dict[str, Any]:
    return {
        "formula": "offset + experiment_seed * seed_stride + task_index * task_stride + episode "
        "(+ split_index * split_stride for eval; source demos use experiment_seed 0)",
        "offsets": dict(OFFSETS),
        "seed_stride": SEED_STRIDE,
        "task_stride": TASK_STRIDE,
        "split_stride": SPLIT_STRIDE,
    }


def domain_versions() -> dict[str, str]:
    """Each domain the experiment uses -> `NAME@VERSION`, so a report says which version it measured."""
    from expres.clients.sim.domains import load_domain

    names = sorted({SOURCE_DOMAIN, TARGET_DOMAIN, *OOD_DOMAIN.values()})
    return {name: load_domain(name).label for name in names}


def build_results(
    ledger: Ledger, config: ExperimentConfig, run_id: str, command: str, notes: list[str]
) -> dict[str, Any]:
    rollouts, adaptations, retrieval, memory, demos, attempts, invocations = [], [], [], [], [], [], []
    online_attempts, online_adaptations, online_evaluations, online_canaries = [], [], [], []
    online_steered: list[dict[str, Any]] = []
    takeovers: list[dict[str, Any]] = []  # the operator's, of the single shot's and the loop's attempts
    videos: list[str] = []
    for key, data in ledger.items():
        kind = key.split("/")[1] if "/" in key else key
        if "/takeover/" in key:
            takeovers.append(data)
        elif kind == "online":
            if "/attempt/" in key:
                online_attempts.append(data)
            elif "/eval/" in key:
                online_evaluations.append(data)
            elif f"/{ONLINE_STEERED_EVAL}/" in key:
                online_steered.append(data)
            elif key.endswith("/adapt"):
                online_adaptations.append(data)
            elif key.endswith("/canary"):
                online_canaries.append(data)
        elif kind == "eval":
            rollouts.append(data)
            if data.get("video"):
                videos.append(data["video"])
        elif kind == "adapt":
            adaptations.append(data)
        elif kind == "retrieval":
            retrieval.extend(data["measurements"])
        elif kind == "memory":
            memory.append(data)
        elif key.startswith("source/") or kind == "demo":
            demos.append({"key": key, **data})
        elif kind == "attempt":
            attempts.append(data)
        elif key.startswith("run/invocation/"):
            invocations.append(data)
    recorded_notes = [n for _, d in ledger.items("run/invocation/") for n in d.get("notes", [])]
    return {
        "run_id": run_id,
        "command": command,
        "machine": machine(),
        "config": config.to_dict(),
        "fingerprint": config.fingerprint(),
        "models": list(config.models),
        "seed_plan": seed_plan_doc(),
        "domains": domain_versions(),
        "duration_s": round(sum(float(i.get("duration_s", 0)) for i in invocations), 1),
        "invocations": invocations,
        "rollouts": rollouts,
        "adaptations": adaptations,
        "retrieval": retrieval,
        "memory": memory,
        "demonstrations": demos,
        "attempts": attempts,
        "online_attempts": online_attempts,
        "online_adaptations": online_adaptations,
        "online_evaluations": online_evaluations,
        "online_steered_evaluations": online_steered,
        "online_canaries": online_canaries,
        "takeovers": takeovers,
        "videos": videos,
        "notes": list(dict.fromkeys(recorded_notes + notes)),
    }
