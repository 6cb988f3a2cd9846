"""score_bc and score_bc_per_record: batching, successes only, the adapter checked, validation."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from expres.services.policy.adaptation import score_bc, score_bc_per_record
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.lora import ADAPTER_METADATA_FILE, AdapterError
from tests.support.policy import write_lora_adapter

from .conftest import random_record


def _forward_sizes(policy: EmbeddedPolicy, monkeypatch: pytest.MonkeyPatch) -> list[int]:
    sizes: list[int] = []
    real_forward = policy.trunk_forward

    def forward(trunk: Any, embeddings: np.ndarray, *args: Any) -> tuple[torch.Tensor, torch.Tensor]:
        sizes.append(len(embeddings))
        return real_forward(trunk, embeddings, *args)

    monkeypatch.setattr(policy, "trunk_forward", forward)
    return sizes


def test_score_bc_scores_the_successes_in_batches_of_64_or_the_size_asked(
    tiny_policy: EmbeddedPolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(11)
    records = [random_record(tiny_policy, rng, True) for _ in range(65)]
    one_by_one = np.array([score_bc_per_record(tiny_policy, [r])[0] for r in records])
    sizes = _forward_sizes(tiny_policy, monkeypatch)
    assert score_bc(tiny_policy, records) == pytest.approx(float(one_by_one.mean()), rel=1e-5)
    assert sizes == [64, 1]
    sizes.clear()
    assert score_bc(tiny_policy, records[:5], batch_size=2) == pytest.approx(
        float(one_by_one[:5].mean()), rel=1e-5
    )
    assert sizes == [2, 2, 1]
    sizes.clear()
    mixed = [records[0], random_record(tiny_policy, rng, False), records[1], records[2]]
    per_record = score_bc_per_record(tiny_policy, mixed, batch_size=2)  # the failure is skipped
    assert sizes == [2, 1] and per_record.dtype == np.float64
    np.testing.assert_allclose(per_record, one_by_one[:3], rtol=1e-5)


def test_score_bc_loads_the_adapter_asked_for_and_checks_it_fits(
    tiny_policy: EmbeddedPolicy, tmp_path: Path
) -> None:
    rng = np.random.default_rng(12)
    records = [random_record(tiny_policy, rng, True) for _ in range(3)]
    adapter = write_lora_adapter(tiny_policy, tmp_path / "adapter", scale=3.0)
    base = score_bc_per_record(tiny_policy, records)
    adapted = score_bc_per_record(tiny_policy, records, adapter)
    assert np.abs(adapted - base).min() > 1e-3  # the adapter's weights were used
    np.testing.assert_array_equal(adapted, score_bc_per_record(tiny_policy, records, str(adapter)))
    for key in ("base_checkpoint_id", "encoder_id"):
        other = write_lora_adapter(tiny_policy, tmp_path / key, scale=3.0)
        metadata = json.loads((other / ADAPTER_METADATA_FILE).read_text())
        (other / ADAPTER_METADATA_FILE).write_text(json.dumps({**metadata, key: "another"}))
        with pytest.raises(AdapterError, match=f"was trained for {key} 'another'"):
            score_bc_per_record(tiny_policy, records, other)


def test_score_bc_validation_names_the_record(tiny_policy: EmbeddedPolicy) -> None:
    rng = np.random.default_rng(13)
    good = random_record(tiny_policy, rng, True)
    failure = random_record(tiny_policy, rng, False)
    with pytest.raises(ValueError, match="^score_bc needs at least one success record$"):
        score_bc_per_record(tiny_policy, [failure])
    bad = dataclasses.replace(good, embedding=good.embedding[:5])
    # Indexed among the successes: the failure before it does not count.
    with pytest.raises(ValueError, match=r"^records\[1\]\.embedding must have shape \(\d+,\), got \(5,\)$"):
        score_bc_per_record(tiny_policy, [good, failure, bad])
    bad_chunk = dataclasses.replace(good, action_chunk=good.action_chunk[:2])
    shape = rf"\({tiny_policy.chunk_size}, {tiny_policy.action_dim}\)"
    with pytest.raises(
        ValueError, match=rf"^records\[0\]\.action_chunk must have shape {shape}, got \(2, 7\)$"
    ):
        score_bc_per_record(tiny_policy, [bad_chunk])
