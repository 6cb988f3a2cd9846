"""The adapter sweep's records carry each episode's real outcome, not a blanket success label."""

from __future__ import annotations

import numpy as np

from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.workflows.pretrain.data import FrameDataset
from expres.services.workflows.sweep import dataset_records


def test_dataset_records_are_labelled_by_the_experts_outcome(tiny_policy: EmbeddedPolicy) -> None:
    rng = np.random.default_rng(0)
    n, chunk = 6, tiny_policy.chunk_size
    data = FrameDataset(
        frames=rng.integers(0, 256, size=(n, 3, 32, 32), dtype=np.uint8),
        states=rng.normal(size=(n, 5)).astype(np.float32),
        chunks=rng.uniform(-0.05, 0.05, size=(n, chunk, 7)).astype(np.float32),
        objects=np.zeros((n, 1, 3), np.float32),
        object_mask=np.ones((n, 1), bool),
        task_index=np.zeros(n, np.int64),
        episode_index=np.array([0, 0, 0, 1, 1, 1]),
        tasks=["cube"],
        instructions=["lift the cube"],
        episodes=[
            {"task": "cube", "seed": 1, "success": True},
            {"task": "cube", "seed": 2, "success": False},
        ],
    )
    records = dataset_records(tiny_policy, data)
    assert [r.success for r in records] == [True, True, True, False, False, False]
    assert all(r.instruction == "lift the cube" for r in records)
