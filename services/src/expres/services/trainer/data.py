"""The training data of one job, from the memory service: anchors, the held-out successes of the
forgetting gate, and the retrieval-augmented batches (paper 4.3) turned into `TrainingBatch`es.

Only stored embeddings travel (paper 4.1), unless the job trains the encoder: then the frames the
memory keeps beside them come too (`frames`), fetched once per experience.
"""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from expres.clients.sdk import APIError, MemoryClient
from expres.clients.sdk.images import frame_array
from expres.schemas.jobs import AdaptationSpec
from expres.schemas.memory import (
    FRAMES_PER_REQUEST,
    AnchorBatch,
    BatchRequest,
    Experience,
    RetrievalFilters,
)
from expres.services.policy.job_config import JobConfig
from expres.services.policy.records import TrainingBatch, TrainingRecord

MAX_ANCHORS_PER_REQUEST = 512


class NoTrainingData(ValueError):
    """The job's selection holds no experience to learn from."""


@dataclass(frozen=True)
class JobData:
    anchors: list[Experience]
    held_out: list[Experience]  # successes of this cycle's episodes kept out of training
    earlier: list[Experience]  # successes from earlier cycles (tasks, domains): the forgetting set
    # Every episode the gate scores: none of their experiences may reach a training batch.
    gate_episodes: frozenset[str] = frozenset()


def collect(memory: MemoryClient, spec: AdaptationSpec, config: JobConfig, cycle: int) -> JobData:
    """Anchors (the spec's episodes, or everything inserted during `cycle`), minus held-out episodes."""
    if spec.episode_ids:
        selected = [
            e
            for episode in spec.episode_ids
            for e in memory.iter_experiences(episode_id=episode, include_embedding=True)
        ]
    else:
        selected = list(memory.iter_experiences(cycle=cycle, include_embedding=True))
    if not selected:
        where = f"episodes {spec.episode_ids}" if spec.episode_ids else f"cycle {cycle}"
        raise NoTrainingData(f"no experiences to adapt on in {where}")
    knobs = config.knobs
    seed = config.adaptation.seed
    held_episodes = _held_out_episodes(
        {e.episode_id for e in selected if e.success},
        knobs.holdout_fraction,
        knobs.holdout_min_episodes,
        seed,
    )
    anchors = [
        e
        for e in selected
        if e.episode_id not in held_episodes
        and (e.success or knobs.failure_anchors)
        and (knobs.robot_success_anchors or not e.success or e.source == "demonstration")
    ]
    held_out = [e for e in selected if e.episode_id in held_episodes]
    if knobs.demo_anchors:
        demos = _site_demonstrations(memory, {e.domain for e in selected}, {e.id for e in selected})
        anchors += demos
        selected += demos
    anchors = anchors[: knobs.max_anchors]
    # The forgetting set: whole episodes of earlier cycles, kept out of replay like the held-out ones,
    # so the gate scores successes the candidate never trained on.
    trained_episodes = {e.episode_id for e in selected}
    earlier_all = [
        e
        for e in memory.iter_experiences(success=True, include_embedding=True)
        if e.cycle < cycle and e.episode_id not in trained_episodes
    ]
    # Replay needs most of them: one in `holdout_fraction` (at least one when two or more exist).
    earlier_episodes = _held_out_episodes(
        {e.episode_id for e in earlier_all}, knobs.holdout_fraction, 2, seed + 1
    )
    earlier = _sample(
        (e for e in earlier_all if e.episode_id in earlier_episodes), knobs.max_gate_records, seed
    )
    gate_episodes = frozenset(held_episodes | {e.episode_id for e in earlier})
    return JobData(anchors, held_out, earlier, gate_episodes)


def _site_demonstrations(memory: MemoryClient, domains: set[str], known: set[int]) -> list[Experience]:
    """The successful expert steps stored for the selection's domains, other than those selected."""
    return [
        e
        for domain in sorted(domains)
        for e in memory.iter_experiences(
            domain=domain, source="demonstration", success=True, include_embedding=True
        )
        if e.id not in known
    ]


def _held_out_episodes(episodes: set[str], fraction: float, minimum: int, seed: int) -> set[str]:
    """A seeded `fraction` of the episodes (at least one); none when fewer than `minimum` exist."""
    if len(episodes) < minimum or fraction <= 0:
        return set()
    count = max(1, round(fraction * len(episodes)))
    return set(random.Random(seed).sample(sorted(episodes), count))


def training_batches(
    memory: MemoryClient,
    data: JobData,
    config: JobConfig,
    encoder_id: str,
    cycle: int,
    frames: dict[int, np.ndarray] | None = None,
) -> list[TrainingBatch]:
    """`frames`: when given, the records carry their experience's frame, fetched into it as needed
    (the anchors' only, with `encoder_frames` "anchors")."""
    if not config.uses_memory:
        # naive: plain behaviour cloning on the new successes, nothing retrieved.
        anchors = [e for e in data.anchors if e.success]
        if frames is not None:
            fetch_frames(memory, anchors, frames)
        return [TrainingBatch(anchor=record(e, frames)) for e in anchors]
    knobs = config.knobs
    held = sorted(data.gate_episodes)
    # The job's data starts in the first cycle its anchors were stored in (not the store's counter: every
    # job advances it). -E draws from that cycle on; replay draws what came before it, so when a job
    # trains on a site's accumulated episodes (several cycles) they are anchors, never replay.
    data_cycle = min((e.cycle for e in data.anchors), default=cycle)
    drawn: list[AnchorBatch] = []
    for start in range(0, len(data.anchors), MAX_ANCHORS_PER_REQUEST):
        chunk = data.anchors[start : start + MAX_ANCHORS_PER_REQUEST]
        answer = memory.batches(
            BatchRequest(
                encoder_id=encoder_id,
                anchor_ids=[e.id for e in chunk],
                n_success=knobs.n_success,
                n_failure=knobs.n_failure,
                k=knobs.k,
                retrieval=config.retrieval,
                replay=config.replay,
                replay_cycle=data_cycle,
                n_replay=knobs.n_replay,
                same_task=knobs.same_task,
                exclude_same_episode=knobs.exclude_same_episode,
                filters=RetrievalFilters(exclude_episode_ids=held),
                seed=config.adaptation.seed + start,
            )
        )
        drawn += answer.batches
    if frames is not None:
        framed = (
            data.anchors
            if knobs.encoder_frames == "anchors"
            else [
                e
                for batch in drawn
                for e in (
                    batch.anchor,
                    *(s.record for s in (*batch.successes, *batch.failures, *batch.replayed)),
                )
                if e is not None
            ]
        )
        fetch_frames(memory, framed, frames)
    batches: list[TrainingBatch] = []
    for batch in drawn:
        assert batch.anchor is not None  # stored anchors always come back with their record
        batches.append(
            TrainingBatch(
                anchor=record(batch.anchor, frames),
                successes=[record(s.record, frames) for s in batch.successes],
                failures=[record(s.record, frames) for s in batch.failures],
                replayed=[record(s.record, frames) for s in batch.replayed],
            )
        )
    # A failure anchor that retrieved no success has nothing to imitate (failures never enter L_BC).
    return [b for b in batches if any(r.success for r in b.records)]


def fetch_frames(
    memory: MemoryClient, experiences: Iterable[Experience], frames: dict[int, np.ndarray]
) -> None:
    """Adds to `frames` (experience id -> uint8 (H, W, 3)) the stored frames of `experiences` it lacks;
    an experience stored without one stays absent (it goes in with its embedding)."""
    wanted = sorted({e.id for e in experiences} - set(frames))
    for start in range(0, len(wanted), FRAMES_PER_REQUEST):
        try:
            answer = memory.frames(wanted[start : start + FRAMES_PER_REQUEST])
        except APIError as exc:
            if exc.status_code in (404, 405):  # a memory service from before frames: it keeps none
                return
            raise
        for stored in answer.frames:
            frames[stored.id] = frame_array(stored.frame)


def record(experience: Experience, frames: Mapping[int, np.ndarray] | None = None) -> TrainingRecord:
    if experience.embedding is None:
        raise ValueError(f"experience {experience.id} came without its embedding")
    built = TrainingRecord.from_mapping(experience.model_dump())
    frame = None if frames is None else frames.get(experience.id)
    return built if frame is None else dataclasses.replace(built, frame=frame)


def records(
    experiences: Sequence[Experience], frames: Mapping[int, np.ndarray] | None = None
) -> list[TrainingRecord]:
    return [record(e, frames) for e in experiences]


def _sample(items: Iterable[Experience], size: int, seed: int) -> list[Experience]:
    """A uniform sample of at most `size` items in one pass (reservoir sampling)."""
    rng = random.Random(seed)
    chosen: list[Experience] = []
    for index, item in enumerate(items):
        if index < size:
            chosen.append(item)
        else:
            slot = rng.randint(0, index)
            if slot < size:
                chosen[slot] = item
    return chosen
