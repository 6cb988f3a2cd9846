"""`expres bench flood`: one robot flooding the inference service beside seven normal ones, with keys
per robot and the per-key rate limits on, then off: the normal robots' act latency and how many of
their outcome reports were acknowledged, quiet and during the flood.

The stack runs as child processes (`LocalStack`) with `EXPRES_AUTH_KEYS=true`; the normal robots are
`expres.services.benchmarks.robots.Robot` threads (act every query of an episode, then report its
outcome, retrying a 429 or 503 after its Retry-After); the flooder acts and reports outcomes in a
tight loop, ignoring Retry-After, on several threads of a process of its own, so that its client work
does not hold the normal robots' interpreter lock and the figures measure the services.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from expres.clients.sdk import MemoryClient
from expres.clients.sdk.inference_api import act as act_call
from expres.clients.sdk.inference_api import report_outcome as outcome_call
from expres.clients.supervisor import LocalStack
from expres.schemas.defaults import EXECUTE_STEPS
from expres.services.benchmarks.faults import FAST_SERVICE_ENV
from expres.services.benchmarks.robots import Robot, merge_tallies
from expres.services.benchmarks.trainer import INSTRUCTION

ADMIN_KEY = "bench-flood-admin-key"
EPISODE_MARK = "flood-episode-id"  # replaced by each episode's id in the pre-encoded bodies


@dataclass(frozen=True)
class FloodSettings:
    checkpoint: Path | None = None  # None: the shipped one
    service_env: dict[str, str] = field(default_factory=dict)
    normal_robots: int = 7
    flood_threads: int = 4
    phase_s: float = 20.0
    # A normal robot queries every EXECUTE_STEPS control steps: at 20 Hz, 5 queries a second.
    robot_pace_s: float = 0.2
    rate_limits: dict[str, str] | None = None  # None: the services' defaults
    # Quiet and flooded phases alternate this many times per stack; the report gives each figure's
    # median over them (a 20 s phase's p99 rests on a handful of samples, and this VM's speed drifts).
    repeats: int = 1


class Flooder(threading.Thread):
    """Act then report, as fast as the answers come, never waiting for Retry-After. The request bodies
    are encoded once and sent as bytes: on one shared machine the flooder's own encoding would compete
    with the services for the cores, and the bench would measure the flooder's client instead of how
    the services protect the other robots."""

    def __init__(self, url: str, key: str, stop: threading.Event, index: int) -> None:
        super().__init__(name=f"flooder-{index}", daemon=True)
        self.url, self.key, self.stop_event, self.index = url, key, stop, index
        self.sent = self.refused = self.acknowledged = self.failed = 0
        rng = np.random.default_rng(1000 + index)
        frame = rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
        actions = rng.uniform(-0.02, 0.02, size=(EXECUTE_STEPS, 7)).round(5)
        self.act_call = act_call(INSTRUCTION, frame, episode_id=EPISODE_MARK, step_index=0, wire_format="raw")
        self.outcome_call = outcome_call(
            EPISODE_MARK, success=True, executed_actions=actions, task="bench_task"
        )

    def run(self) -> None:
        headers = {"Authorization": f"Bearer {self.key}", "Content-Type": "application/json"}
        with httpx.Client(base_url=self.url, timeout=15.0, headers=headers) as http:
            episode = 0
            while not self.stop_event.is_set():
                episode_id = f"flood{self.index}-ep{episode}"
                episode += 1
                for call in (self.act_call, self.outcome_call):
                    self.sent += 1
                    try:
                        answer = http.request(
                            call.method,
                            call.path.replace(EPISODE_MARK, episode_id),
                            content=(call.content or b"").replace(EPISODE_MARK.encode(), episode_id.encode()),
                        )
                    except httpx.HTTPError:
                        self.failed += 1
                        break
                    if answer.status_code == 429:
                        self.refused += 1
                        break
                    if answer.status_code >= 400:
                        self.failed += 1
                        break
                    self.acknowledged += 1


def _flood_process(url: str, key: str, threads: int, seconds: float, counts: Any) -> None:
    """The flooding robot: `threads` Flooders for `seconds`, their summed counts put on `counts`."""
    stop = threading.Event()
    flooders = [Flooder(url, key, stop, i) for i in range(threads)]
    for flooder in flooders:
        flooder.start()
    time.sleep(seconds)
    stop.set()
    for flooder in flooders:
        flooder.join(timeout=120)
    counts.put(
        {name: sum(getattr(f, name) for f in flooders) for name in ("sent", "refused", "acknowledged")}
    )


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _phase(
    url: str, keys: list[str], flood_key: str | None, settings: FloodSettings, first_robot: int
) -> dict[str, Any]:
    """`first_robot`: the index of the first normal robot (its episode ids), distinct per phase."""
    stop = threading.Event()
    robots = [
        Robot(first_robot + i, url, stop, api_key=key, pace_s=settings.robot_pace_s)
        for i, key in enumerate(keys)
    ]
    spawn = multiprocessing.get_context("spawn")  # never fork a process that runs threads
    counts = spawn.Queue()
    flooder = (
        spawn.Process(
            target=_flood_process, args=(url, flood_key, settings.flood_threads, settings.phase_s, counts)
        )
        if flood_key
        else None
    )
    if flooder is not None:
        flooder.start()
    for thread in robots:
        thread.start()
    time.sleep(settings.phase_s)
    stop.set()
    for thread in robots:
        thread.join(timeout=120)
    flood = counts.get(timeout=180) if flooder is not None else {"sent": 0, "refused": 0, "acknowledged": 0}
    if flooder is not None:
        flooder.join(timeout=60)
    tally = merge_tallies([robot.tally for robot in robots])
    reported = len(tally.acknowledged) + len(tally.unacknowledged) + len(tally.unexpected)
    return {
        "normal_acts": tally.acts,
        "act_p50_ms": _percentile(tally.act_ms, 50),
        "act_p99_ms": _percentile(tally.act_ms, 99),
        "outcomes_reported": reported,
        "outcomes_acknowledged": len(tally.acknowledged),
        "normal_rate_limited": tally.rate_limited,
        "act_failures": len(tally.act_failures),
        "flood_sent": flood["sent"],
        "flood_refused_429": flood["refused"],
        "flood_acknowledged": flood["acknowledged"],
    }


def _stack_phases(root: Path, settings: FloodSettings, limits: dict[str, str] | None) -> dict[str, Any]:
    env = {
        **FAST_SERVICE_ENV,
        **settings.service_env,
        "EXPRES_API_KEY": ADMIN_KEY,
        "EXPRES_AUTH_KEYS": "true",
    }
    if settings.checkpoint is not None:
        env["EXPRES_CHECKPOINT"] = str(settings.checkpoint)
    if limits is not None:
        env["EXPRES_RATE_LIMITS"] = json.dumps(limits)
    with LocalStack(root, env) as stack:
        stack.memory.start(wait_for="/readyz")
        with MemoryClient(stack.memory.url, api_key=ADMIN_KEY) as admin:
            service_key = admin.create_key("inference-1", "service").key
            keys = [admin.create_key(f"arm-{i}", "robot").key for i in range(settings.normal_robots + 1)]
        inference = stack.service("inference", EXPRES_MEMORY_API_KEY=service_key).start(wait_for="/readyz")
        quiet: list[dict[str, Any]] = []
        flood: list[dict[str, Any]] = []
        for repeat in range(settings.repeats):
            quiet.append(_phase(inference.url, keys[:-1], None, settings, first_robot=1000 * repeat + 100))
            flood.append(
                _phase(inference.url, keys[:-1], keys[-1], settings, first_robot=1000 * repeat + 200)
            )
    return {
        "quiet": _median_phase(quiet),
        "flood": _median_phase(flood),
        "repeats": {"quiet": quiet, "flood": flood},
    }


def _median_phase(phases: list[dict[str, Any]]) -> dict[str, Any]:
    """Each figure's median over the repeats (counts too: a typical phase)."""
    if len(phases) == 1:
        return dict(phases[0])
    merged: dict[str, Any] = {}
    for key in phases[0]:
        values = [p[key] for p in phases if p[key] is not None]
        merged[key] = float(np.median(values)) if values else None
        if values and all(isinstance(v, int) for v in values):
            merged[key] = int(round(merged[key]))
    return merged


def run_flood(settings: FloodSettings, root: Path | None = None) -> dict[str, Any]:
    """Quiet and flooded phases with the rate limits (`settings.rate_limits`, else the defaults), then the
    flooded phase again with the limits off."""
    with tempfile.TemporaryDirectory(prefix="expres-flood-") as scratch:
        base = Path(root or scratch)
        limited = _stack_phases(base / "limited", settings, settings.rate_limits)
        unlimited = _stack_phases(base / "unlimited", settings, {})
    return {
        "settings": {
            "normal_robots": settings.normal_robots,
            "flood_threads": settings.flood_threads,
            "phase_s": settings.phase_s,
            "rate_limits": settings.rate_limits or "defaults",
            "repeats": settings.repeats,
        },
        "with_limits": limited,
        "without_limits": unlimited,
    }


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    return f"{value:.1f}" if isinstance(value, float) else str(value)


def format_flood(report: dict[str, Any]) -> str:
    columns = [
        ("quiet", report["with_limits"]["quiet"]),
        ("flood, limits on", report["with_limits"]["flood"]),
        ("quiet (limits off)", report["without_limits"]["quiet"]),
        ("flood, limits off", report["without_limits"]["flood"]),
    ]
    rows = [
        ("normal robots' act p50 (ms)", "act_p50_ms"),
        ("normal robots' act p99 (ms)", "act_p99_ms"),
        ("normal robots' acts", "normal_acts"),
        ("normal outcomes acknowledged / reported", None),
        ("normal robots' 429s", "normal_rate_limited"),
        ("flooder's calls sent", "flood_sent"),
        ("flooder's calls refused 429", "flood_refused_429"),
        ("flooder's calls answered", "flood_acknowledged"),
    ]
    lines = ["| | " + " | ".join(name for name, _ in columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for label, key in rows:
        if key is None:
            cells = [f"{c['outcomes_acknowledged']} / {c['outcomes_reported']}" for _, c in columns]
        else:
            cells = [_cell(c[key]) for _, c in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    quiet, flood = report["with_limits"]["quiet"]["act_p99_ms"], report["with_limits"]["flood"]["act_p99_ms"]
    if quiet and flood:
        lines.append("")
        lines.append(f"act p99 during the flood / quiet, limits on: {flood / quiet:.2f}x (target <= 1.5x)")
    quiet_off = report["without_limits"]["quiet"]["act_p99_ms"]
    flood_off = report["without_limits"]["flood"]["act_p99_ms"]
    if quiet_off and flood_off:
        lines.append(f"act p99 during the flood / quiet, limits off: {flood_off / quiet_off:.2f}x")
    repeats = report["settings"].get("repeats", 1)
    if repeats > 1:
        ratios = [
            f["act_p99_ms"] / q["act_p99_ms"]
            for q, f in zip(
                report["with_limits"]["repeats"]["quiet"],
                report["with_limits"]["repeats"]["flood"],
                strict=True,
            )
            if q["act_p99_ms"] and f["act_p99_ms"]
        ]
        lines.append(
            f"(medians of {repeats} alternating quiet/flood phases per stack; the limits-on ratio of each "
            f"pair: {', '.join(f'{r:.2f}x' for r in ratios)})"
        )
    return "\n".join(lines)


def run_benchmark(args: argparse.Namespace) -> int:
    settings = FloodSettings(
        normal_robots=args.robots,
        flood_threads=args.flood_threads,
        phase_s=args.seconds,
        rate_limits=json.loads(args.rate_limits) if args.rate_limits else None,
        repeats=args.repeats,
    )
    report = run_flood(settings)
    print(format_flood(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0
