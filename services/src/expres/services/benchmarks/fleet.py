"""`expres bench fleet`: a fleet on one machine. PostgreSQL, 2 memory replicas, 2 inference replicas and
2 trainers on loopback, driven by robot processes through the real SDK; beside it the same load on one
SQLite node (1 + 1 + 1). Then the memory's scale figures on PostgreSQL per experience count.

The load, per node layout: `robots` processes, each a loop of episodes (`steps` acts through the
inference replica `robot % replicas`, then the outcome report, retried on 503); after a quarter of the
run `jobs` adaptations are queued, alternating between the inference replicas, and the trainers race
for them. A probe writes one experience through one memory replica and times until the other retrieves
it (the replication delay; none on one node). After the load: every acknowledged outcome stored once,
every job run once (one claim, succeeded) with exactly one adapter.

Both layouts share the machine's cores with the robots, so the figures compare layouts on one machine;
they are not a fleet's capacity (which grows with machines, not with replicas on two cores).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from expres.clients.pg_cluster import PostgresCluster
from expres.clients.sdk import ExpresClient, MemoryClient
from expres.clients.supervisor import ServiceProcess
from expres.services.benchmarks.robots import RobotTally, merge_tallies, robot_process, stored_once
from expres.services.benchmarks.trainer import INSTRUCTION, post_adaptation_data

FLEET_SERVICE_ENV = {
    "HF_HUB_OFFLINE": "1",
    "TRANSFORMERS_OFFLINE": "1",
    "EXPRES_AUTO_ADAPT": "false",  # the benchmark queues its jobs itself, a known number
    "EXPRES_ADAPTER_POLL_S": "0.5",
    "EXPRES_POLL_S": "0.2",
    "EXPRES_HEARTBEAT_S": "1",
    "EXPRES_LEASE_S": "30",
    "EXPRES_REPLICATION_POLL_S": "0.5",
}


@dataclass
class FleetSettings:
    robots: int = 16
    seconds: float = 30.0
    steps: int = 3  # acts per episode
    jobs: int = 4
    job_overrides: dict[str, Any] = field(default_factory=lambda: {"steps": 5})
    checkpoint: Path | None = None
    service_env: dict[str, str] = field(default_factory=dict)  # e.g. EXPRES_EMBEDDING_DIM of a tiny one
    probe_every_s: float = 0.25
    demonstrations: int = 6  # what the jobs train on (with the robots' outcomes)


# --- the stack -----------------------------------------------------------------------------------------
@dataclass
class Node:
    """The services of one layout, started in order; `close()` stops them (last started first)."""

    memories: list[ServiceProcess]
    inferences: list[ServiceProcess]
    trainers: list[ServiceProcess]

    def close(self) -> None:
        for child in reversed([*self.memories, *self.inferences, *self.trainers]):
            child.stop()


def _start_node(root: Path, settings: FleetSettings, replicas: int, database_url: str | None) -> Node:
    env = {**FLEET_SERVICE_ENV, **settings.service_env, "EXPRES_DATA_DIR": str(root / "memory-data")}
    if settings.checkpoint is not None:
        env["EXPRES_CHECKPOINT"] = str(settings.checkpoint)
    if database_url is not None:
        env["EXPRES_DATABASE_URL"] = database_url

    def child(name: str, index: int, extra: dict[str, str]) -> ServiceProcess:
        process = ServiceProcess(name, {**env, **extra})
        process.log_path = root / "logs" / f"{name}-{index}.log"
        return process

    # Memory replicas share the data directory (the adapter files), as a volume would in compose.
    node = Node([child("memory", i, {}) for i in range(replicas)], [], [])
    try:
        for memory in node.memories:
            memory.start(wait_for="/readyz")
        for i in range(replicas):
            own = {"EXPRES_MEMORY_URL": node.memories[i].url, "EXPRES_DATA_DIR": str(root / f"node-{i}")}
            node.inferences.append(child("inference", i, own).start(wait_for="/readyz"))
            node.trainers.append(child("trainer", i, own).start(wait_for="/readyz"))
    except BaseException:
        node.close()
        raise
    return node


# --- the probe: replication delay ----------------------------------------------------------------------
class ReplicationProbe(threading.Thread):
    """Writes one experience through replica A, times until replica B retrieves it (alternating A/B),
    then deletes it: a probe must not become training data of the jobs running meanwhile. Its action
    chunk has the stored experiences' shape, so even a job that catches one in flight can read it."""

    def __init__(self, memory_urls: list[str], dim: int, every_s: float) -> None:
        super().__init__(name="replication-probe", daemon=True)
        self.urls = memory_urls
        self.dim = dim
        self.every_s = every_s
        self.stop_event = threading.Event()
        self.delays_ms: list[float] = []
        self.missed = 0

    def run(self) -> None:
        rng = np.random.default_rng(12345)
        encoder: str | None = None
        chunk: list[list[float]] = []
        with httpx.Client(timeout=30.0) as http:
            probe = 0
            while not self.stop_event.wait(self.every_s):
                writer, reader = self.urls[probe % 2], self.urls[(probe + 1) % 2]
                vector = rng.normal(size=self.dim)
                vector /= np.linalg.norm(vector)
                if encoder is None:
                    sample = http.get(f"{writer}/v1/experiences", params={"limit": 1}).json()["items"][0]
                    encoder, chunk = sample["encoder_id"], [[0.0] * 7] * len(sample["action_chunk"])
                item = {
                    "embedding": vector.tolist(),
                    "encoder_id": encoder,
                    "instruction": INSTRUCTION,
                    "instruction_tokens": [1],
                    "task": "probe",
                    "domain": "probe",
                    "episode_id": f"probe-{probe}",
                    "step_index": 0,
                    "action_chunk": chunk,
                    "success": True,
                    "source": "policy",
                }
                answer = http.post(f"{writer}/v1/experiences", json={"items": [item]})
                probe += 1
                if answer.status_code != 201:
                    self.missed += 1
                    continue
                (written,) = answer.json()["ids"]
                start = time.perf_counter()
                query = {
                    "queries": [vector.tolist()],
                    "encoder_id": encoder,
                    "k": 1,
                    "buffers": ["success"],
                    "filters": {"task": "probe"},
                }
                while time.perf_counter() - start < 10.0:
                    hits = http.post(f"{reader}/v1/retrieve", json=query).json()["results"][0]["success"][
                        "hits"
                    ]
                    if hits and hits[0]["id"] == written:
                        self.delays_ms.append(1000 * (time.perf_counter() - start))
                        break
                    time.sleep(0.002)
                else:
                    self.missed += 1
                http.delete(f"{writer}/v1/experiences/{written}")


# --- one layout under load -----------------------------------------------------------------------------
def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _run_layout(
    root: Path, settings: FleetSettings, replicas: int, database_url: str | None
) -> dict[str, Any]:
    node = _start_node(root, settings, replicas, database_url)
    try:
        with httpx.Client(base_url=node.inferences[0].url, timeout=300.0) as api:
            post_adaptation_data(api, demonstrations=settings.demonstrations, failures=2, frames=6)
        dim = int(httpx.get(f"{node.memories[0].url}/v1/stats", timeout=30).json()["embedding_dim"])
        probe = (
            ReplicationProbe([m.url for m in node.memories], dim, settings.probe_every_s)
            if replicas > 1
            else None
        )
        context = multiprocessing.get_context("spawn")
        results = context.Queue()
        robots = [
            context.Process(
                target=robot_process,
                args=(
                    i,
                    node.inferences[i % replicas].url,
                    settings.seconds,
                    settings.steps,
                    results,
                    "fleet-r",
                ),
                daemon=True,
            )
            for i in range(settings.robots)
        ]
        started = time.monotonic()
        for robot in robots:
            robot.start()
        if probe is not None:
            probe.start()
        time.sleep(settings.seconds / 4)
        job_ids = []
        # Each job names its data (the demonstrations and failures posted above): a job that ran
        # advances the cycle, and a later one would find nothing new in the next.
        episodes = [f"bench-demo-{i}" for i in range(settings.demonstrations)] + [
            "bench-fail-0",
            "bench-fail-1",
        ]
        for j in range(settings.jobs):
            with ExpresClient(node.inferences[j % replicas].url, timeout=60.0) as client:
                job = client.create_adaptation(
                    method="full", episode_ids=episodes, overrides=settings.job_overrides
                )
                job_ids.append(job.id)
        tally = merge_tallies([RobotTally(**results.get(timeout=settings.seconds + 300)) for _ in robots])
        elapsed = time.monotonic() - started
        for robot in robots:
            robot.join(timeout=30)
        if probe is not None:
            probe.stop_event.set()
            probe.join(timeout=30)
        jobs = _jobs_outcome(node, job_ids)
        checked = stored_once(node.memories[0].url, tally)
        stored = {
            "acknowledged_outcomes": len(tally.acknowledged),
            "missing": len(checked["missing"]),
            "duplicated": len(checked["duplicated"]),
        }
    finally:
        node.close()
    act_ms, outcome_ms = tally.act_ms, tally.outcome_ms
    failed = tally.act_failures + tally.unexpected + [f"{e}: not acknowledged" for e in tally.unacknowledged]
    return {
        "layout": f"{replicas} memory + {replicas} inference + {replicas} trainer"
        + (" on PostgreSQL" if database_url else " on SQLite"),
        "robots": settings.robots,
        "seconds": round(elapsed, 1),
        "acts_per_s": len(act_ms) / elapsed,
        "outcomes_per_s": len(outcome_ms) / elapsed,
        "act_p50_ms": _percentile(act_ms, 50),
        "act_p99_ms": _percentile(act_ms, 99),
        "outcome_p50_ms": _percentile(outcome_ms, 50),
        "outcome_p99_ms": _percentile(outcome_ms, 99),
        "replication_p50_ms": _percentile(probe.delays_ms, 50) if probe else None,
        "replication_p99_ms": _percentile(probe.delays_ms, 99) if probe else None,
        "replication_probes": len(probe.delays_ms) if probe else 0,
        "replication_missed": probe.missed if probe else 0,
        "failed_requests": len(failed),
        "refused_and_retried": tally.refusals + tally.act_refused + tally.rate_limited,
        "failures": failed[:5],
        **jobs,
        **stored,
    }


def _jobs_outcome(node: Node, job_ids: list[str], timeout_s: float = 600.0) -> dict[str, Any]:
    """Waits for the jobs; each must have succeeded after one claim and published exactly one adapter."""
    with MemoryClient(node.memories[0].url, timeout=30.0) as memory:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            jobs = [memory.get_job(job_id) for job_id in job_ids]
            if all(job.state in ("succeeded", "failed", "cancelled") for job in jobs):
                break
            time.sleep(1.0)
        adapters = memory.list_adapters()
    per_job = {job_id: sum(adapter.job_id == job_id for adapter in adapters) for job_id in job_ids}
    workers = {job.worker_id for job in jobs}
    return {
        "jobs": len(job_ids),
        "jobs_succeeded": sum(job.state == "succeeded" for job in jobs),
        "jobs_claimed_more_than_once": sum(job.attempts != 1 for job in jobs),
        "jobs_without_exactly_one_adapter": sum(count != 1 for count in per_job.values()),
        "trainers_that_ran_jobs": len(workers - {None}),
        "job_errors": [job.error for job in jobs if job.error][:3],
    }


# --- scale figures on PostgreSQL -----------------------------------------------------------------------
def _rss_mb() -> float:
    """This process's resident memory now (Linux), not its peak."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def scale_figures(
    cluster: PostgresCluster, counts: list[int], dim: int, queries: int = 100
) -> list[dict[str, Any]]:
    """Per count: insert throughput, start-up rebuild time and index memory, retrieval p50 (exact, IVF)."""
    from expres.schemas.memory import ExperienceIn
    from expres.services.memory.config import MemorySettings
    from expres.services.memory.store import ExperienceStore

    rows = []
    rng = np.random.default_rng(0)
    for count in counts:
        url = cluster.create_database(f"scale_{count}_{os.getpid()}")
        settings = MemorySettings(
            data_dir=Path(tempfile.mkdtemp(prefix="expres-scale-")),
            database_url=url,
            embedding_dim=dim,
            success_capacity=10_000_000,
            failure_capacity=10_000_000,
        )
        store = ExperienceStore(settings, url)
        batch = 1000
        start = time.perf_counter()
        for first in range(0, count, batch):
            size = min(batch, count - first)
            vectors = rng.normal(size=(size, dim)).astype(np.float32)
            items = [
                ExperienceIn(
                    embedding=vectors[i].tolist(),
                    encoder_id="scale",
                    instruction="put the mug on the plate",
                    instruction_tokens=[1, 2, 3],
                    task=f"task{i % 5}",
                    domain="target",
                    episode_id=f"ep{(first + i) // 20}",
                    step_index=(first + i) % 20,
                    action_chunk=[[0.0] * 7] * 4,
                    success=bool(i % 2),
                    source="policy",
                )
                for i in range(size)
            ]
            store.insert(items)
        insert_s = time.perf_counter() - start
        figures: dict[str, Any] = {
            "experiences": count,
            "inserts_per_s": count / insert_s,
            "database_mb": store.bytes_on_disk() / 2**20,
        }
        store.close()
        # Each start-up in a fresh process, so its memory growth is the index's alone.
        context = multiprocessing.get_context("spawn")
        for kind in ("exact", "ivf"):
            with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
                opened = pool.submit(_start_up_figures, settings.model_dump_json(), kind, queries).result()
            figures.update({f"{name}_{kind}": value for name, value in opened.items()})
        rows.append(figures)
    return rows


def _start_up_figures(settings_json: str, kind: str, queries: int) -> dict[str, float]:
    """In a fresh process: the start-up rebuild of a replica (seconds, memory growth), then the p50
    of one top-5 query into the success buffer."""
    from expres.services.memory.config import MemorySettings
    from expres.services.memory.index import RowFilter
    from expres.services.memory.store import ExperienceStore

    settings = MemorySettings.model_validate_json(settings_json).model_copy(update={"index_kind": kind})
    assert settings.database_url is not None
    before = _rss_mb()
    start = time.perf_counter()
    store = ExperienceStore(settings, settings.database_url)
    rebuild_s = time.perf_counter() - start
    grown_mb = _rss_mb() - before
    probes = np.random.default_rng(1).normal(size=(queries, settings.embedding_dim)).astype(np.float32)
    probes /= np.linalg.norm(probes, axis=1, keepdims=True)
    times = []
    for query in probes:
        start = time.perf_counter()
        store.search("success", query[None, :], 5, RowFilter())
        times.append(1000 * (time.perf_counter() - start))
    store.close()
    return {"rebuild_s": rebuild_s, "rss_mb": grown_mb, "retrieve_p50_ms": statistics.median(times)}


# --- the command ---------------------------------------------------------------------------------------
def run_fleet(
    settings: FleetSettings, scale: list[int], dim: int, root: Path | None = None, load: bool = True
) -> dict[str, Any]:
    """`load` False: the scale figures only."""
    root = root or Path(tempfile.mkdtemp(prefix="expres-fleet-"))
    fleet = single = None
    with PostgresCluster() as cluster:
        if load:
            fleet = _run_layout(root / "fleet", settings, 2, cluster.create_database("fleet"))
            single = _run_layout(root / "single", settings, 1, None)
        scaled = scale_figures(cluster, scale, dim) if scale else []
    return {"fleet": fleet, "single": single, "scale": scaled, "root": str(root)}


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


ROWS = (
    ("acts/s", "acts_per_s"),
    ("outcome writes/s", "outcomes_per_s"),
    ("act p50 / p99 (ms)", ("act_p50_ms", "act_p99_ms")),
    ("outcome p50 / p99 (ms)", ("outcome_p50_ms", "outcome_p99_ms")),
    ("replication delay p50 / p99 (ms)", ("replication_p50_ms", "replication_p99_ms")),
    ("replication probes (missed)", ("replication_probes", "replication_missed")),
    ("failed requests", "failed_requests"),
    ("503s retried", "refused_and_retried"),
    ("outcomes acknowledged / missing / duplicated", ("acknowledged_outcomes", "missing", "duplicated")),
    ("jobs queued / succeeded", ("jobs", "jobs_succeeded")),
    ("jobs claimed more than once", "jobs_claimed_more_than_once"),
    ("jobs without exactly one adapter", "jobs_without_exactly_one_adapter"),
    ("trainers that ran jobs", "trainers_that_ran_jobs"),
)


def format_fleet(report: dict[str, Any]) -> str:
    fleet, single = report["fleet"], report["single"]
    lines: list[str] = []
    if fleet is not None and single is not None:
        lines += [
            f"{fleet['robots']} robot processes, {fleet['seconds']:.0f} s / {single['seconds']:.0f} s of load",
            f"| | {fleet['layout']} | {single['layout']} |",
            "|---|---|---|",
        ]
    for label, keys in ROWS if fleet is not None and single is not None else ():
        cells = []
        for side in (fleet, single):
            if isinstance(keys, tuple):
                cells.append(" / ".join(_cell(side.get(k)) for k in keys))
            else:
                cells.append(_cell(side.get(keys)))
        lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
    if report["scale"]:
        lines += [
            "",
            "Memory on PostgreSQL per experience count (in process; a replica's start-up in a fresh process "
            "each, its RSS growth = the indexes; IVF is trained once a buffer holds 40 per cell, exact before):",
            "| experiences | inserts/s | database MB | start-up rebuild exact / IVF (s) | RSS growth exact / IVF "
            "(MB) | retrieve top-5 p50 exact / IVF (ms) |",
            "|---|---|---|---|---|---|",
        ]
        for row in report["scale"]:
            lines.append(
                f"| {row['experiences']:,} | {row['inserts_per_s']:.0f} | {row['database_mb']:.0f} "
                f"| {row['rebuild_s_exact']:.1f} / {row['rebuild_s_ivf']:.1f} "
                f"| {row['rss_mb_exact']:.0f} / {row['rss_mb_ivf']:.0f} "
                f"| {row['retrieve_p50_ms_exact']:.2f} / {row['retrieve_p50_ms_ivf']:.2f} |"
            )
    return "\n".join(lines)


def run_benchmark(args: argparse.Namespace) -> int:
    settings = FleetSettings(
        robots=args.robots,
        seconds=args.seconds,
        jobs=args.jobs,
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
    )
    scale = [int(n) for n in args.scale.split(",") if n.strip()]
    report = run_fleet(settings, scale, args.dim, load=not args.scale_only)
    print(json.dumps(report, indent=2) if args.json else format_fleet(report))
    if args.scale_only:
        return 0
    healthy = all(
        side["failed_requests"] == 0
        and side["missing"] == 0
        and side["duplicated"] == 0
        and side["jobs_succeeded"] == side["jobs"]
        and side["jobs_claimed_more_than_once"] == 0
        and side["jobs_without_exactly_one_adapter"] == 0
        for side in (report["fleet"], report["single"])
    )
    return 0 if healthy else 1
