"""Retrieval (paper 4.3) and retrieval-augmented batch construction over an `ExperienceStore`.

Probabilities: p_i = max(sim_i, 0) * w_i / sum_j max(sim_j, 0) * w_j over the top-k of one buffer.
A non-positive similarity means the experience points away from the query; it is not relevant context,
so it gets probability 0. If every hit is non-positive, p_i falls back to w_i / sum_j w_j (recency
only), so a non-empty buffer always yields samples.
"""

from __future__ import annotations

import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from expres.schemas.memory import (
    AnchorBatch,
    BatchRequest,
    BatchResponse,
    BufferHits,
    BufferName,
    Experience,
    QueryResult,
    RetrievalFilters,
    RetrievedExperience,
    RetrieveRequest,
    RetrieveResponse,
    SampledExperience,
)
from expres.services.common.exceptions import InvalidInputError
from expres.services.memory.index import RowFilter
from expres.services.memory.store import ExperienceStore
from expres.services.memory.vectors import unit_embeddings


def sampling_probabilities(similarities: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """p_i of the module docstring; `similarities` and `weights` are 1-D over one buffer's hits."""
    if len(similarities) == 0:
        return np.empty(0)
    scores = np.maximum(similarities.astype(np.float64), 0.0) * weights
    total = scores.sum()
    if total > 0:
        return scores / total
    return weights / weights.sum()


def draw(rng: np.random.Generator, probabilities: np.ndarray, n: int) -> np.ndarray:
    """Indices of n draws by `probabilities`, without replacement while enough candidates have a
    positive probability; beyond that each such candidate appears once and the rest are redrawn with
    replacement, so a non-empty buffer always fills its n places."""
    positive = int((probabilities > 0).sum())
    if n == 0 or positive == 0:
        return np.empty(0, dtype=np.int64)
    if positive >= n:
        return rng.choice(len(probabilities), size=n, replace=False, p=probabilities)
    every = rng.permutation(np.flatnonzero(probabilities > 0))
    extra = rng.choice(len(probabilities), size=n - positive, replace=True, p=probabilities)
    return np.concatenate([every, extra])


def row_filter(
    filters: RetrievalFilters,
    since_cycle: int | None = None,
    exclude_ids: Sequence[int] = (),
    exclude_episode_ids: Sequence[str] = (),
    task: str | None = None,
    before_cycle: int | None = None,
) -> RowFilter:
    if task is not None and filters.task is not None and task != filters.task:
        # The anchor's own task and the request's task filter disagree: nothing may be drawn.
        return RowFilter(task=filters.task, before_cycle=0)
    return RowFilter(
        task=task if task is not None else filters.task,
        domain=filters.domain,
        source=filters.source,
        instruction=filters.instruction,
        since_cycle=since_cycle,
        before_cycle=before_cycle,
        exclude_ids=frozenset(filters.exclude_ids) | frozenset(int(i) for i in exclude_ids),
        exclude_episode_ids=frozenset(filters.exclude_episode_ids) | frozenset(exclude_episode_ids),
    )


# A retrieval whose search reads at most this many float32 rows runs on the event loop: a scan this short
# costs less than the hop to a worker thread and back, and holds the loop no longer than a frame decode.
INLINE_SCAN_ROWS = 8192


def runs_inline(store: ExperienceStore, request: RetrieveRequest) -> bool:
    """Whether the retrieval is cheap and will not wait: no records (a database read), no write holding
    or waiting for the index (a refit can take seconds), and a small scan. A write that starts in the
    instant between this check and the search is still waited for, once, for that write's time."""
    if request.include_records or store.writing:
        return False
    return len(request.queries) * store.scan_rows(request.buffers) <= INLINE_SCAN_ROWS


def retrieve(store: ExperienceStore, request: RetrieveRequest) -> RetrieveResponse:
    queries = store.query_vectors(request.queries, request.encoder_id, "queries.{index}")
    filters = row_filter(request.filters)
    per_buffer: dict[BufferName, list[BufferHits]] = {}
    for buffer in dict.fromkeys(request.buffers):
        found = store.search(buffer, queries, request.k, filters)
        hits_per_query = []
        for query in range(len(queries)):
            keep = found.ids[query] >= 0
            ids, similarities = found.ids[query][keep], found.similarities[query][keep]
            weights = store.weights(found.cycles[query][keep])
            probabilities = sampling_probabilities(similarities, weights)
            hits_per_query.append((ids, similarities, weights, probabilities))
        records = (
            _records(store, [i for ids, *_ in hits_per_query for i in ids], request.include_embeddings)
            if request.include_records
            else {}
        )
        summaries = records or store.summaries(buffer, [i for ids, *_ in hits_per_query for i in ids])
        per_buffer[buffer] = [
            BufferHits(
                k=found.k,
                size=found.size,
                hits=[
                    RetrievedExperience(
                        id=int(i),
                        similarity=float(similarity),
                        weight=float(weight),
                        probability=float(probability),
                        task=summaries[int(i)].task,
                        domain=summaries[int(i)].domain,
                        episode_id=summaries[int(i)].episode_id,
                        step_index=summaries[int(i)].step_index,
                        record=records.get(int(i)),
                    )
                    for i, similarity, weight, probability in zip(*hits, strict=True)
                    if int(i) in summaries  # deleted since the search: not a hit any more
                ],
            )
            for hits in hits_per_query
        ]
    results = [
        QueryResult(**{buffer: hits[query] for buffer, hits in per_buffer.items()})
        for query in range(len(queries))
    ]
    return RetrieveResponse(results=results, cycle=store.cycle)


def _records(store: ExperienceStore, ids: Sequence[int], embeddings: bool = True) -> dict[int, Experience]:
    """The records of search hits; a hit deleted since the search (within a replica's lag) is absent."""
    unique = sorted({int(i) for i in ids})
    records = store.get_many(unique, include_embedding=embeddings, missing_ok=True)
    return {record.id: record for record in records}


@dataclass
class _Anchor:
    vector: np.ndarray
    record: Experience | None
    episode_id: str
    task: str


@dataclass
class _Draw:
    experience_id: int
    similarity: float | None
    weight: float
    probability: float


def _anchors(store: ExperienceStore, request: BatchRequest) -> list[_Anchor]:
    if not request.anchor_ids and not request.anchors:
        raise InvalidInputError("anchor_ids", "give at least one anchor (anchor_ids or anchors)")
    store.check_encoder([request.encoder_id], "encoder_id")
    stored = store.get_many(request.anchor_ids, include_embedding=True, field="anchor_ids")
    for position, record in enumerate(stored):
        if record.encoder_id != request.encoder_id:
            raise InvalidInputError(f"anchor_ids.{position}", f"encoded by {record.encoder_id!r}")
    anchors = [_Anchor(np.asarray(r.embedding, dtype=np.float32), r, r.episode_id, r.task) for r in stored]
    if request.anchors:
        vectors = unit_embeddings(
            [a.embedding for a in request.anchors], store.dim, "anchors.{index}.embedding"
        )
        anchors += [_Anchor(vectors[i], None, a.episode_id, a.task) for i, a in enumerate(request.anchors)]
    return anchors


@dataclass
class _Pool:
    """What one anchor may draw from in one buffer; `similarities` is None for uniform sampling (-R)."""

    ids: np.ndarray
    similarities: np.ndarray | None
    weights: np.ndarray
    probabilities: np.ndarray

    def draws(self, rng: np.random.Generator, n: int) -> list[_Draw]:
        return [
            _Draw(
                int(self.ids[j]),
                None if self.similarities is None else float(self.similarities[j]),
                float(self.weights[j]),
                float(self.probabilities[j]),
            )
            for j in draw(rng, self.probabilities, n)
        ]


def _anchor_filter(request: BatchRequest, anchor: _Anchor, since_cycle: int | None) -> RowFilter:
    # With same-episode exclusion a stored anchor leaves with its own episode, so its id need not be
    # listed: the anchors of one episode then share a filter, and `_pools` one search.
    own = [anchor.record.id] if anchor.record is not None and not request.exclude_same_episode else []
    return row_filter(
        request.filters,
        since_cycle=since_cycle,
        exclude_ids=own,
        exclude_episode_ids=[anchor.episode_id] if request.exclude_same_episode else [],
        task=anchor.task if request.same_task else None,
    )


def _pools(
    store: ExperienceStore,
    request: BatchRequest,
    buffer: BufferName,
    anchors: list[_Anchor],
    filters: list[RowFilter],
) -> list[_Pool]:
    """One pool per anchor; anchors with the same filter are searched together as one query matrix."""
    groups: dict[RowFilter, list[int]] = {}
    for position, anchor_filter in enumerate(filters):
        groups.setdefault(anchor_filter, []).append(position)
    pools: list[_Pool | None] = [None] * len(anchors)
    for anchor_filter, members in groups.items():
        if request.retrieval:
            queries = np.stack([anchors[i].vector for i in members])
            found = store.search(buffer, queries, request.k, anchor_filter)
            for row, position in enumerate(members):
                keep = found.ids[row] >= 0
                similarities = found.similarities[row][keep]
                weights = store.weights(found.cycles[row][keep])
                pools[position] = _Pool(
                    found.ids[row][keep],
                    similarities,
                    weights,
                    sampling_probabilities(similarities, weights),
                )
        else:
            # Ablation -R: uniform over the whole (filtered) buffer, no similarity, no recency weighting.
            pool = _uniform_pool(store, buffer, anchor_filter)
            for position in members:
                pools[position] = pool
    return cast(list[_Pool], pools)  # every position belongs to exactly one group


def _replay_pool(store: ExperienceStore, request: BatchRequest) -> _Pool:
    """Experience replay: every success inserted before the anchors' cycle, uniformly, whatever its task
    or domain (the request's filters still apply, so held-out episodes stay out)."""
    before = request.replay_cycle if request.replay_cycle is not None else store.cycle
    return _uniform_pool(store, "success", row_filter(request.filters, before_cycle=before))


def _uniform_pool(store: ExperienceStore, buffer: BufferName, pool_filter: RowFilter) -> _Pool:
    ids, cycles = store.candidates(buffer, pool_filter)
    uniform = np.full(len(ids), 1.0 / len(ids)) if len(ids) else np.empty(0)
    return _Pool(ids, None, store.weights(cycles), uniform)


def build_batches(store: ExperienceStore, request: BatchRequest) -> BatchResponse:
    """For each anchor: itself + sample(R_s, n_success) + sample(R_f, n_failure) (paper 4.3), plus
    `n_replay` uniform draws from earlier cycles' successes."""
    anchors = _anchors(store, request)
    seed = request.seed if request.seed is not None else secrets.randbelow(2**31)
    # Ablation -E: only what was inserted since the anchors' first cycle (the current one by default).
    since_cycle = (
        None
        if request.replay
        else (request.replay_cycle if request.replay_cycle is not None else store.cycle)
    )
    filters = [_anchor_filter(request, anchor, since_cycle) for anchor in anchors]
    wanted: dict[BufferName, int] = {"success": request.n_success, "failure": request.n_failure}
    pools = {
        buffer: _pools(store, request, buffer, anchors, filters) if n else [] for buffer, n in wanted.items()
    }
    replay_pool = _replay_pool(store, request) if request.replay and request.n_replay else None
    drawn: list[tuple[list[_Draw], list[_Draw], list[_Draw]]] = []
    for position in range(len(anchors)):
        rng = np.random.default_rng([seed, position])  # per anchor: adding anchors never reshuffles others
        successes, failures = (
            pools[buffer][position].draws(rng, n) if n else [] for buffer, n in wanted.items()
        )
        replayed = replay_pool.draws(rng, request.n_replay) if replay_pool is not None else []
        drawn.append((successes, failures, replayed))
    records = _records(store, [d.experience_id for group in drawn for part in group for d in part])

    def sampled(group: list[_Draw]) -> list[SampledExperience]:
        return [
            SampledExperience(
                record=records[d.experience_id],
                similarity=d.similarity,
                weight=d.weight,
                probability=d.probability,
            )
            for d in group
            if d.experience_id in records  # deleted since the draw: left out, never a 404
        ]

    batches = [
        AnchorBatch(
            anchor=anchor.record,
            successes=sampled(successes),
            failures=sampled(failures),
            replayed=sampled(replayed),
        )
        for anchor, (successes, failures, replayed) in zip(anchors, drawn, strict=True)
    ]
    return BatchResponse(batches=batches, cycle=store.cycle, seed=seed)
