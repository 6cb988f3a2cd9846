"""Retrieval quality as the paper measures it (section 5.4): for query frames, the mean cosine similarity
of the top-k retrieved experiences against that of randomly sampled ones, and the fraction of retrieved
experiences that come from the query's task. Queries are stored frames of the robot's own episodes,
and never retrieve from their own episode."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

TOP_K = 5
MAX_QUERIES_PER_EPISODE = 64


@dataclass(frozen=True)
class StoredFrame:
    episode_id: str
    task: str
    embedding: np.ndarray


def buffer_contents(memory: Any) -> list[StoredFrame]:
    """Every experience in the success and failure buffers, with its embedding."""
    frames = []
    for placement in ("success", "failure"):
        for item in memory.iter_experiences(placement=placement, include_embedding=True, limit=500):
            frames.append(StoredFrame(item.episode_id, item.task, np.asarray(item.embedding, np.float32)))
    return frames


def episode_queries(memory: Any, episode_id: str) -> list[StoredFrame]:
    items = memory.iter_experiences(episode_id=episode_id, include_embedding=True, limit=500)
    return [StoredFrame(i.episode_id, i.task, np.asarray(i.embedding, np.float32)) for i in items]


def measure(
    memory: Any,
    encoder_id: str,
    episode_ids: Sequence[str],
    contents: Sequence[StoredFrame],
    rng: np.random.Generator,
    k: int = TOP_K,
) -> dict[str, Any]:
    """Mean top-k similarity, random-sampling similarity and same-task fraction over the episodes' frames."""
    top_similarities: list[float] = []
    random_similarities: list[float] = []
    same_task: list[float] = []
    queries_used = 0
    for episode_id in episode_ids:
        queries = episode_queries(memory, episode_id)[:MAX_QUERIES_PER_EPISODE]
        if not queries:
            continue
        pool = [c for c in contents if c.episode_id != episode_id]
        if not pool:
            continue
        pool_matrix = np.stack([c.embedding for c in pool])
        answer = memory.retrieve(
            queries=[q.embedding.tolist() for q in queries],
            encoder_id=encoder_id,
            k=k,
            buffers=["success", "failure"],
            filters={"exclude_episode_ids": [episode_id]},
        )
        for query, result in zip(queries, answer.results, strict=True):
            hits = [
                h for buffer in (result.success, result.failure) if buffer is not None for h in buffer.hits
            ]
            hits = sorted(hits, key=lambda h: h.similarity, reverse=True)[:k]
            if not hits:
                continue
            queries_used += 1
            top_similarities.append(float(np.mean([h.similarity for h in hits])))
            same_task.append(float(np.mean([h.task == query.task for h in hits])))
            drawn = rng.choice(len(pool), size=min(k, len(pool)), replace=False)
            random_similarities.append(float(np.mean(pool_matrix[drawn] @ query.embedding)))
    return {
        "queries": queries_used,
        "k": k,
        "mean_topk_similarity": _mean(top_similarities),
        "random_similarity": _mean(random_similarities),
        "same_task_fraction": _mean(same_task),
    }


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None
