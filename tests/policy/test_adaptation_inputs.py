"""What `adapt` takes in: the trunk's inputs, batch and record validation naming the record."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from expres.services.policy import adaptation
from expres.services.policy.adaptation import AdaptationConfig, adapt
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.records import TrainingBatch, TrainingRecord
from tests.support.policy import STATE_DIM

from .conftest import random_record


def test_forward_records_passes_states_with_a_presence_mask() -> None:
    calls: list[tuple[Any, ...]] = []
    policy = SimpleNamespace(state_dim=3, trunk_forward=lambda *args: calls.append(args) or ("logits", "h"))
    trunk = object()
    state = np.array([1.0, 2.0, 3.0], np.float32)

    def rec(instruction: str, with_state: bool) -> TrainingRecord:
        embedding = np.full(4, float(len(instruction)), np.float32)
        return TrainingRecord(
            embedding, instruction, np.zeros((2, 7), np.float32), True, state=state if with_state else None
        )

    records = [rec("a", False), rec("bb", True)]
    assert adaptation._forward_records(policy, trunk, records) == ("logits", "h")  # type: ignore[arg-type]
    ((got_trunk, embeddings, instructions, states, present),) = calls
    assert got_trunk is trunk and instructions == ["a", "bb"]
    np.testing.assert_array_equal(embeddings, np.stack([r.embedding for r in records]))
    assert states.dtype == np.float32
    np.testing.assert_array_equal(states, [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(present, [False, True])
    # No record has a state, or the policy takes none: no states, the mask still says which are present.
    calls.clear()
    adaptation._forward_records(policy, trunk, [rec("a", False)])  # type: ignore[arg-type]
    assert calls[0][3] is None and calls[0][4].tolist() == [False]
    calls.clear()
    stateless = SimpleNamespace(state_dim=0, trunk_forward=policy.trunk_forward)
    adaptation._forward_records(stateless, trunk, [rec("bb", True)])  # type: ignore[arg-type]
    assert calls[0][3] is None and calls[0][4].tolist() == [True]


def test_check_batches_names_the_batch_group_and_index(tiny_policy: EmbeddedPolicy) -> None:
    rng = np.random.default_rng(14)
    success, failure = random_record(tiny_policy, rng, True), random_record(tiny_policy, rng, False)
    short = dataclasses.replace(success, embedding=success.embedding[:5])
    stateless = dataclasses.replace(success, state=None)
    wrong_state = dataclasses.replace(success, state=np.zeros(2, np.float32))
    fine = TrainingBatch(anchor=stateless, successes=[success], failures=[failure], replayed=[success])
    adaptation._check_batches(tiny_policy, [fine])  # a record without a state is valid
    cases = [
        (TrainingBatch(anchor=short), r"batches\[1\]\.anchor\.embedding must have shape"),
        (
            TrainingBatch(anchor=success, successes=[success, short]),
            r"batches\[1\]\.successes\[1\]\.embedding",
        ),
        (TrainingBatch(anchor=success, failures=[failure, short]), r"batches\[1\]\.failures\[1\]\.embedding"),
        (TrainingBatch(anchor=success, replayed=[short]), r"batches\[1\]\.replayed\[0\]\.embedding"),
        (
            TrainingBatch(anchor=wrong_state),
            rf"^batches\[1\]\.anchor\.state must have shape \({STATE_DIM},\), got \(2,\)$",
        ),
        (
            TrainingBatch(anchor=success, replayed=[success, wrong_state]),
            rf"^batches\[1\]\.replayed\[1\]\.state must have shape \({STATE_DIM},\), got \(2,\)$",
        ),
        (
            TrainingBatch(anchor=success, successes=[failure]),
            r"^batches\[1\]\.successes holds a record with success=False$",
        ),
        (
            TrainingBatch(anchor=success, failures=[success]),
            r"^batches\[1\]\.failures holds a record with success=True$",
        ),
        (
            TrainingBatch(anchor=success, replayed=[failure]),
            r"^batches\[1\]\.replayed holds a record with success=False$",
        ),
    ]
    for batch, message in cases:
        with pytest.raises(ValueError, match=message):
            adaptation._check_batches(tiny_policy, [fine, batch])
    with pytest.raises(ValueError, match=r"^batches\[1\] must be a TrainingBatch, got dict$"):
        adaptation._check_batches(tiny_policy, [fine, {}])  # type: ignore[list-item]


def test_a_records_source_says_whether_it_is_a_demonstration() -> None:
    row = {"embedding": [1.0, 0.0], "instruction": "x", "action_chunk": [[0.0] * 7], "success": True}
    assert TrainingRecord.from_mapping({**row, "source": "demonstration"}).demonstration
    assert not TrainingRecord.from_mapping({**row, "source": "policy"}).demonstration
    assert not TrainingRecord.from_mapping(row).demonstration
    with pytest.raises(ValueError, match=r"^record.source must be 'demonstration' or 'policy', got 'human'$"):
        TrainingRecord.from_mapping({**row, "source": "human"})


def test_adapting_on_nothing_is_refused_with_a_reason(tiny_policy: EmbeddedPolicy, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^adapt needs at least one training batch$"):
        adapt(tiny_policy, [], AdaptationConfig(steps=1), output_dir=tmp_path / "adapter")
