"""Tiny policies for fast tests: a few thousand parameters, random weights, synthetic statistics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from expres.services.policy.action_tokenizer import ActionTokenizer
from expres.services.policy.adaptation import AdaptationConfig, adapt
from expres.services.policy.checkpoint import save_checkpoint
from expres.services.policy.config import ActionConfig, EncoderConfig, PolicyConfig, TrunkConfig
from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from expres.services.policy.model import ActionSpace, VLAModel
from expres.services.policy.normalization import ActionNormalizer, StateNormalizer
from expres.services.policy.records import TrainingBatch, TrainingRecord

STATE_DIM = 5

TINY = PolicyConfig(
    encoder=EncoderConfig(image_size=32, channels=(8, 16), semantic_dim=24, spatial_dim=8, keypoint_stage=0),
    trunk=TrunkConfig(
        d_model=32, n_layers=2, n_heads=2, mlp_ratio=2, embedding_tokens=2, hidden_dim=16, state_dim=STATE_DIM
    ),
    action=ActionConfig(chunk_size=4, action_dim=7, n_bins=32),
)


def tiny_action_space(seed: int = 0) -> ActionSpace:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.05, 0.05, size=(500, 7)).astype(np.float32)
    actions[:, 6] = np.where(rng.random(500) > 0.5, 1.0, -1.0)
    states = rng.normal(size=(200, STATE_DIM)).astype(np.float32)
    return ActionSpace(
        ActionNormalizer.fit(actions, 6), ActionTokenizer(TINY.action.n_bins), StateNormalizer.fit(states)
    )


def make_tiny_checkpoint(directory: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    save_checkpoint(
        directory, VLAModel(TINY), tiny_action_space(seed), {"data": "synthetic test", "seed": seed}
    )
    return directory


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    return make_tiny_checkpoint(tmp_path / "tiny")


@pytest.fixture
def tiny_policy(tiny_checkpoint: Path) -> EmbeddedPolicy:
    return load_policy(tiny_checkpoint)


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
