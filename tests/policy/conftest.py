"""Tiny policies for fast tests (tests/support/policy.py's checkpoint), random batches, two adapters."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from expres.services.policy.adaptation import AdaptationConfig, adapt
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.records import TrainingBatch, TrainingRecord
from tests.support.policy import STATE_DIM


def random_record(
    policy: EmbeddedPolicy,
    rng: np.random.Generator,
    success: bool,
    instruction: str = "put the mug in the bowl",
) -> TrainingRecord:
    embedding = rng.normal(size=policy.embed_dim).astype(np.float32)
    chunk = rng.uniform(-0.05, 0.05, size=(policy.chunk_size, policy.action_dim)).astype(np.float32)
    chunk[:, 6] = 1.0 if rng.random() > 0.5 else -1.0
    return TrainingRecord(
        embedding=embedding / np.linalg.norm(embedding),
        instruction=instruction,
        action_chunk=chunk,
        success=success,
        state=rng.normal(size=STATE_DIM).astype(np.float32),
    )


def random_batches(policy: EmbeddedPolicy, n: int, seed: int = 0) -> list[TrainingBatch]:
    rng = np.random.default_rng(seed)
    return [
        TrainingBatch(
            anchor=random_record(policy, rng, True),
            successes=[random_record(policy, rng, True) for _ in range(3)],
            failures=[random_record(policy, rng, False) for _ in range(2)],
        )
        for _ in range(n)
    ]


FAST_ADAPTATION = AdaptationConfig(learning_rate=5e-2, epochs=1, grad_accumulation=2, bf16_autocast=False)


@pytest.fixture
def two_adapters(tiny_policy: EmbeddedPolicy, tmp_path: Path) -> tuple[Path, Path]:
    """Two different LoRA adapters trained briefly on random batches."""
    first = adapt(
        tiny_policy, random_batches(tiny_policy, 4, seed=1), FAST_ADAPTATION, output_dir=tmp_path / "a"
    ).adapter_dir
    second = adapt(
        tiny_policy, random_batches(tiny_policy, 4, seed=2), FAST_ADAPTATION, output_dir=tmp_path / "b"
    ).adapter_dir
    return first, second
