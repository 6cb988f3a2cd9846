"""One adaptation job from claim to published adapter (Algorithm 1 plus the gate), free of threads.

Stages: read the cycle, collect the data, build the batches, train (`expres.services.policy.adaptation.adapt`),
gate against the serving adapter, publish to the registry, advance the memory's cycle counter. The job
reports each stage and every training step through `Reporter`; `Reporter.should_stop` is honoured
between batches and before anything is published.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from expres.clients.sdk import Conflict, MemoryClient
from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.jobs import Adapter, AdapterMetadata, Job
from expres.services.policy.adaptation import (
    AdaptationCancelled,
    adapt,
    adapts_encoder,
    warm_start_mismatch,
)
from expres.services.policy.job_config import JobConfig, job_config
from expres.services.policy.protocol import AdaptablePolicy, FrameAdaptablePolicy
from expres.services.trainer import data, gate

logger = logging.getLogger("expres.trainer")
# Per-batch lists are kept in the adapter's metadata file; the job gets the summary and the curve.
_PER_BATCH_METRICS = ("loss", "bc_loss", "thcl_loss", "branches")


class Reporter(Protocol):
    def stage(self, message: str, step: int = 0, total: int = 0) -> None: ...

    def metrics(self, values: dict[str, Any], urgent: bool = False) -> None: ...

    def should_stop(self) -> bool: ...


@dataclass
class JobOutcome:
    result: dict[str, Any]
    metrics: dict[str, Any] = field(default_factory=dict)


def run_job(
    policy: AdaptablePolicy,
    memory: MemoryClient,
    job: Job,
    reporter: Reporter,
    work_dir: Path,
    deployment_overrides: dict[str, Any] | None = None,
) -> JobOutcome:
    started = time.perf_counter()
    spec = job.spec
    config = job_config(spec, deployment_overrides, policy.adaptation_defaults)
    if spec.base_checkpoint_id and spec.base_checkpoint_id != policy.checkpoint_id:
        raise ValueError(
            f"job adapts checkpoint {spec.base_checkpoint_id}, this worker holds {policy.checkpoint_id}"
        )
    # A job re-run after a lost lease keeps the cycle its first attempt saw (the counter may have moved).
    cycle = int(job.metrics["cycle"]) if "cycle" in job.metrics else memory.stats().cycle
    published = _published_adapter(memory, job.id)
    if published is not None:
        # The earlier attempt published, then lost its lease: finish that attempt's work, train nothing.
        reporter.stage("already published by an earlier attempt")
        published_cycle = int(published.metrics.get("cycle", cycle))
        return _finish(memory, published, published_cycle, spec.activate, dict(job.metrics), started)
    reporter.metrics({"cycle": cycle, "config": config.to_dict()}, urgent=True)
    reporter.stage("collecting experiences")
    job_data = data.collect(memory, spec, config, cycle)
    reporter.stage("building retrieval-augmented batches")
    encoder = config.encoder_training
    if encoder is not None and not isinstance(policy, FrameAdaptablePolicy):
        reporter.metrics({"encoder_training_skipped": f"{type(policy).__name__} cannot train its encoder"})
        encoder = None
    frames: dict[int, np.ndarray] | None = {} if encoder is not None else None
    batches = data.training_batches(memory, job_data, config, policy.encoder_id, cycle, frames)
    if not batches:
        raise data.NoTrainingData(
            "no success to imitate: the selection and the success buffer hold failures only"
        )
    if encoder is not None and not any(r.frame is not None and r.success for b in batches for r in b.records):
        # The memory kept no frame of these experiences (the inference service's `keep_frames`): the
        # job still adapts the trunk, and says why the encoder stayed frozen.
        reporter.metrics({"encoder_training_skipped": "no success of the batches was stored with its frame"})
        encoder = frames = None
    elif encoder is not None:
        # Rows without a frame enter the trunk with the base encoder's embedding, another space than
        # the one it serves on: how many cloned rows that is, is worth seeing.
        successes = [r for b in batches for r in b.records if r.success]
        reporter.metrics(
            {
                "records_with_frames": sum(r.frame is not None for b in batches for r in b.records),
                "success_records": len(successes),
                "success_records_with_frames": sum(r.frame is not None for r in successes),
            }
        )
    reporter.metrics(
        {
            "anchors": len(job_data.anchors),
            "held_out": len(job_data.held_out),
            "earlier": len(job_data.earlier),
        }
    )
    output = work_dir / job.id
    shutil.rmtree(output, ignore_errors=True)
    total = config.adaptation.optimizer_steps(len(batches))
    site = spec.site or DEFAULT_SITE
    with tempfile.TemporaryDirectory(prefix="expres-warm-") as scratch:
        start_from = (
            _warm_start(policy, memory, site, config, Path(scratch), reporter, encoder is not None)
            if config.knobs.warm_start
            else None
        )
        reporter.stage("training", 0, total)
        result = adapt(
            policy,
            batches,
            config.adaptation,
            progress=lambda done, count: reporter.stage("training", done, count),
            should_stop=reporter.should_stop,
            output_dir=output,
            init_adapter_dir=start_from,
            encoder=encoder,
        )
    summary = {k: v for k, v in result.metrics.items() if k not in _PER_BATCH_METRICS}
    reporter.metrics(summary)
    reporter.stage("gating against the serving adapter", total, total)
    verdict = _gate(
        policy,
        memory,
        site,
        result.adapter_dir,
        job_data,
        config.knobs.gate_epsilon,
        config.knobs.gate_z,
        frames,
    )
    if reporter.should_stop():
        raise AdaptationCancelled("stopped before publishing")
    reporter.stage("publishing", total, total)
    try:
        adapter = memory.upload_adapter(
            result.adapter_dir,
            AdapterMetadata(
                job_id=job.id,
                site=site,
                base_checkpoint_id=policy.checkpoint_id,
                encoder_id=policy.encoder_id,
                method=spec.method,
                metrics={**summary, "gate": verdict, "activate": spec.activate, "cycle": cycle},
                description=f"{spec.method} adaptation for site {site} on {len(job_data.anchors)} anchors of cycle {cycle}",
            ),
        )
    except Conflict:
        # Another attempt of this job published while this one trained (its lease had expired).
        published = _published_adapter(memory, job.id)
        if published is None:
            raise
        adapter = published
    shutil.rmtree(output, ignore_errors=True)
    return _finish(memory, adapter, cycle, spec.activate, {**summary, "gate": verdict}, started)


def _warm_start(
    policy: AdaptablePolicy,
    memory: MemoryClient,
    site: str,
    config: JobConfig,
    scratch: Path,
    reporter: Reporter,
    trains_encoder: bool,
) -> Path | None:
    """The site's serving adapter, downloaded, when it can start this job; None (a fresh LoRA) when the
    site serves the base or an adapter of another checkpoint or LoRA shape (the reason is reported)."""
    active = memory.active_adapter(site).adapter
    reason = None
    if active is None:
        reason = "the site serves the base model"
    elif active.base_checkpoint_id != policy.checkpoint_id or active.encoder_id != policy.encoder_id:
        reason = f"adapter {active.id} was trained on another checkpoint"
    directory = None
    if reason is None and active is not None:
        directory = memory.download_adapter(active.id, scratch / active.id)
        reason = warm_start_mismatch(directory, config.adaptation, trains_encoder)
    if reason is not None:
        reporter.metrics({"warm_start_from": None, "warm_start_skipped": reason})
        return None
    reporter.metrics({"warm_start_from": active.id if active else None})
    return directory


def _published_adapter(memory: MemoryClient, job_id: str) -> Adapter | None:
    return next((adapter for adapter in memory.list_adapters() if adapter.job_id == job_id), None)


def _finish(
    memory: MemoryClient,
    adapter: Adapter,
    cycle: int,
    activate: bool,
    metrics: dict[str, Any],
    started: float,
) -> JobOutcome:
    """Advance the cycle past the adapted data (once, whichever attempt gets here) and report."""
    try:
        new_cycle = memory.advance_cycle(expected_cycle=cycle).cycle
    except Conflict:
        new_cycle = memory.stats().cycle  # already advanced (by this job's earlier attempt)
    verdict = adapter.metrics.get("gate")
    logger.info(
        "adaptation published", extra={"job_id": adapter.job_id, "adapter_id": adapter.id, "gate": verdict}
    )
    return JobOutcome(
        result={
            "adapter_id": adapter.id,
            "gate": verdict,
            "cycle": cycle,
            "new_cycle": new_cycle,
            "activate": activate,
        },
        metrics={**metrics, "total_wall_time_s": time.perf_counter() - started},
    )


def _gate(
    policy: AdaptablePolicy,
    memory: MemoryClient,
    site: str,
    candidate: Path,
    job_data: data.JobData,
    epsilon: float,
    z: float,
    frames: dict[int, np.ndarray] | None,
) -> dict[str, Any]:
    """Against what serves the job's site now (its active adapter, or the base), each scored as it
    serves: an adapter with its own encoder on the records' frames (`frames`, fetched as needed)."""
    active = memory.active_adapter(site).adapter
    compatible = (
        active is not None
        and active.base_checkpoint_id == policy.checkpoint_id
        and active.encoder_id == policy.encoder_id
    )
    with tempfile.TemporaryDirectory(prefix="expres-current-") as scratch:
        current_id = active.id if active is not None and compatible else None
        current_dir = memory.download_adapter(current_id, Path(scratch) / current_id) if current_id else None
        held, before = job_data.held_out, job_data.earlier
        on_frames = any(d is not None and adapts_encoder(d) for d in (candidate, current_dir))
        if on_frames:
            # An adapter with its own encoder never serves on the base encoder's features: both sides are
            # scored, paired, on the successes stored with their frame only.
            frames = {} if frames is None else frames
            data.fetch_frames(memory, [*held, *before], frames)
            held = [e for e in held if e.id in frames]
            before = [e for e in before if e.id in frames]
        episodes = {
            "held_out": [e.episode_id for e in held if e.success],
            "earlier": [e.episode_id for e in before if e.success],
        }
        verdict = gate.evaluate(
            policy,
            candidate,
            current_dir,
            current_id,
            data.records(held, frames),
            data.records(before, frames),
            epsilon,
            episodes,
            z,
        )
        if on_frames:
            verdict["scored_on_frames"] = True
            verdict["left_out_without_frame"] = (
                len(job_data.held_out) - len(held) + len(job_data.earlier) - len(before)
            )
        return verdict
