"""Pre-training pieces on synthetic frames (no simulator): losses fall, data and augmentation behave."""

from pathlib import Path

import numpy as np
import pytest
import torch

from expres.services.policy.augment import AugmentConfig, augment
from expres.services.policy.model import VLAModel
from expres.services.workflows.pretrain.config import PretrainConfig, tiny_pretrain_config
from expres.services.workflows.pretrain.data import FrameDataset, chunk_labels
from expres.services.workflows.pretrain.train import ObjectPositionHead, Pretrainer, _with_state_dim, prepare


def synthetic_dataset(n: int = 64, size: int = 32, chunk: int = 4, seed: int = 0) -> FrameDataset:
    """A bright square whose position sets the action: learnable only by looking at the image."""
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, 3, size, size), np.uint8)
    positions = rng.uniform(0.2, 0.8, size=(n, 2))
    for i, (x, y) in enumerate(positions):
        cx, cy = int(x * size), int(y * size)
        frames[i, :, max(cy - 3, 0) : cy + 3, max(cx - 3, 0) : cx + 3] = 255
    actions = np.zeros((n, 7), np.float32)
    actions[:, :2] = (positions - 0.5) * 0.1
    actions[:, 6] = np.where(positions[:, 0] > 0.5, 1.0, -1.0)
    objects = np.concatenate([positions, np.zeros((n, 1))], 1)[:, None].astype(np.float32)
    return FrameDataset(
        frames=frames,
        states=rng.normal(size=(n, 3)).astype(np.float32),
        chunks=np.repeat(actions[:, None], chunk, 1),
        objects=objects,
        object_mask=np.ones((n, 1), bool),
        task_index=np.zeros(n, np.int64),
        episode_index=np.arange(n),
        tasks=["toy"],
        instructions=["touch the square"],
        episodes=[{"task": "toy"} for _ in range(n)],
    )


def test_a_few_steps_of_both_stages_lower_the_loss(tmp_path: Path):
    torch.manual_seed(0)
    config = tiny_pretrain_config(
        steps=80, frozen_steps=80, learning_rate=3e-3, frozen_learning_rate=3e-3, warmup_steps=5
    )
    trainer = Pretrainer(config, tmp_path)
    dataset = synthetic_dataset()
    architecture = _with_state_dim(config.architecture, dataset.states.shape[1])
    data = prepare(dataset, architecture)
    model = VLAModel(architecture)
    aux = ObjectPositionHead(architecture.encoder.embed_dim, 1)
    trainer.train_end_to_end(model, aux, data, config.steps, "stage_a", evaluate=False)
    a = [row for row in trainer.log.losses if row["stage"] == "stage_a"]
    assert a[-1]["bc"] < a[0]["bc"] - 0.3 and a[-1]["aux"] < a[0]["aux"]
    trainer.train_frozen(model, data, "stage_b", evaluate=False)
    b = [row for row in trainer.log.losses if row["stage"] == "stage_b"]
    assert b[-1]["bc"] < b[0]["bc"]
    assert not any(p.requires_grad for p in model.encoder.parameters())  # stage B froze the encoder


def test_chunk_labels_shift_and_hold_at_the_end():
    actions = np.arange(3 * 7, dtype=np.float32).reshape(3, 7)
    chunks = chunk_labels(actions, 4)
    assert chunks.shape == (3, 4, 7)
    assert np.array_equal(chunks[0, :3], actions)
    assert np.array_equal(chunks[1, 0], actions[1])
    hold = chunks[2, 1]
    assert np.all(hold[:6] == 0) and hold[6] == actions[-1, 6]


def test_dataset_save_load_and_concatenate(tmp_path: Path):
    dataset = synthetic_dataset(8)
    dataset.save(tmp_path / "d.npz")
    again = FrameDataset.load(tmp_path / "d.npz")
    assert np.array_equal(again.frames, dataset.frames) and again.instructions == dataset.instructions
    both = FrameDataset.concatenate([dataset, again])
    assert len(both) == 16 and both.episode_index.max() == 15


def test_augmentation_keeps_shape_range_and_is_reproducible():
    images = torch.rand(6, 3, 32, 32)
    a = augment(images, AugmentConfig(), torch.Generator().manual_seed(1))
    b = augment(images, AugmentConfig(), torch.Generator().manual_seed(1))
    assert a.shape == images.shape and torch.equal(a, b)
    assert a.min() >= 0 and a.max() <= 1 and not torch.allclose(a, images)


def test_pretrain_config_validation():
    with pytest.raises(ValueError, match="execute_steps"):
        PretrainConfig(execute_steps=99).validate()
    with pytest.raises(ValueError, match="at least one demonstration"):
        PretrainConfig(clean_episodes_per_task=0, noisy_episodes_per_task=0).validate()
