"""Small stores and experiences for the memory tests (dimension 8, tiny buffers)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.memory import ExperienceIn
from services.memory.config import MemorySettings
from services.memory.store import ExperienceStore

DIM = 8
ENCODER = "test-encoder"


def experience_payload(embedding: list[float], **overrides: Any) -> dict[str, Any]:
    payload: dict[str, Any] = {
        "embedding": embedding,
        "encoder_id": ENCODER,
        "instruction": "put the mug on the plate",
        "instruction_tokens": [5, 17, 3],
        "task": "mug",
        "domain": "target",
        "episode_id": "ep-0",
        "step_index": 0,
        "action_chunk": [[0.1, 0.0, -0.1, 0.0, 0.0, 0.2, 1.0]] * 4,
        "state": [0.0] * 9,
        "success": True,
        "source": "policy",
    }
    payload.update(overrides)
    return payload


@pytest.fixture
def make_item() -> Callable[..., ExperienceIn]:
    rng = np.random.default_rng(1234)

    def make(embedding: list[float] | None = None, **overrides: Any) -> ExperienceIn:
        vector = embedding if embedding is not None else rng.normal(size=DIM).tolist()
        return ExperienceIn(**experience_payload(vector, **overrides))

    return make


@pytest.fixture
def make_store(tmp_path: Path) -> Callable[..., ExperienceStore]:
    opened: list[ExperienceStore] = []

    def make(**settings: Any) -> ExperienceStore:
        values = {"data_dir": tmp_path, "embedding_dim": DIM, "success_capacity": 5, "failure_capacity": 4}
        values.update(settings)
        store = ExperienceStore.open(MemorySettings(**values))
        opened.append(store)
        return store

    yield make  # type: ignore[misc]
    for store in opened:
        store.close()


def basis(index: int, dim: int = DIM) -> list[float]:
    vector = [0.0] * dim
    vector[index] = 1.0
    return vector
