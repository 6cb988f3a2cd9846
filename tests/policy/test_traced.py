"""The traced serving path computes bitwise what the eager modules compute, through adapter changes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from expres.services.policy.traced import TracedForward
from tests.support.policy import STATE_DIM

INSTRUCTIONS = ["stack the bowls", "knock over the can", "stack the bowls", "push the box"]


def frames(batch: int, size: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (batch, size, size, 3), dtype=np.uint8)


def acts(policy: EmbeddedPolicy, embeddings: np.ndarray, with_state: bool) -> np.ndarray:
    batch = len(embeddings)
    states = (
        np.random.default_rng(3).normal(size=(batch, STATE_DIM)).astype(np.float32) if with_state else None
    )
    return policy.act_from_embedding(embeddings, (INSTRUCTIONS * 3)[:batch], states)


def serving_logits(policy: EmbeddedPolicy, embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The serving trunk's logits through the active adapter's trace and through the module itself."""
    instructions = (INSTRUCTIONS * 3)[: len(embeddings)]
    with torch.inference_mode():
        inputs = policy._trunk_inputs(embeddings, instructions, None, None)[:3]
        traced, _ = policy.serving.trunk(*inputs, policy.active_adapter)
        eager, _ = policy.trunk_forward(policy.checkpoint.model.trunk, embeddings, instructions, None)
    return traced.numpy(), eager.numpy()


@pytest.fixture
def eager_policy(tiny_checkpoint: Path) -> EmbeddedPolicy:
    return load_policy(tiny_checkpoint, traced=False)


def test_traced_embeddings_and_chunks_equal_eager_at_any_batch_and_image_size(
    tiny_policy: EmbeddedPolicy, eager_policy: EmbeddedPolicy
):
    assert tiny_policy.serving.traced_parts == []
    # The first call traces at batch 1; later batches and image sizes reuse the traces.
    for batch, size in ((1, 32), (3, 32), (8, 48), (2, 20)):
        images = frames(batch, size, seed=batch)
        embeddings = tiny_policy.embed(images)
        assert np.array_equal(embeddings, eager_policy.embed(images))
        for with_state in (False, True):
            assert np.array_equal(
                acts(tiny_policy, embeddings, with_state), acts(eager_policy, embeddings, with_state)
            )
    assert tiny_policy.serving.traced_parts == ["encoder", "trunk", "trunk+state"]
    assert eager_policy.serving.traced_parts == []


def test_trunk_traces_follow_adapter_loads_swaps_and_deletes(
    tiny_policy: EmbeddedPolicy, eager_policy: EmbeddedPolicy, two_adapters: tuple[Path, Path]
):
    first, second = two_adapters
    embeddings = tiny_policy.embed(frames(4, 32))
    base, base_eager = serving_logits(tiny_policy, embeddings)
    assert np.array_equal(base, base_eager)

    seen = [base]
    for change in (
        lambda p: p.load_adapter("a", first),
        lambda p: p.load_adapter("b", second),
        lambda p: p.set_adapter("a"),
        lambda p: p.set_adapter("b"),
        lambda p: p.delete_adapter("b"),  # the active one: back to the base
        lambda p: p.set_adapter("a"),
        lambda p: p.delete_adapter("a"),  # the last one: PEFT's layers are removed
    ):
        for policy in (tiny_policy, eager_policy):
            change(policy)
        traced, eager = serving_logits(tiny_policy, embeddings)
        assert np.array_equal(traced, eager)
        assert np.array_equal(acts(tiny_policy, embeddings, True), acts(eager_policy, embeddings, True))
        seen.append(traced)
    # The adapters did change what was served, and the end is the base again.
    assert not np.allclose(seen[3], base, atol=1e-4) and not np.allclose(seen[3], seen[4], atol=1e-4)
    assert np.array_equal(seen[-1], base)


def test_each_adapters_trace_computes_that_adapter_whichever_is_active(
    tiny_policy: EmbeddedPolicy, eager_policy: EmbeddedPolicy, two_adapters: tuple[Path, Path]
):
    """What lets one batch serve several sites: acting with an adapter by name gives what the module
    computes with that adapter active, before and after other adapters were traced and activated."""
    first, second = two_adapters
    embeddings = tiny_policy.embed(frames(4, 32))
    instructions = (INSTRUCTIONS * 3)[:4]
    for policy in (tiny_policy, eager_policy):
        policy.load_adapter("a", first)
        policy.load_adapter("b", second)
    expected = {}
    for name in (None, "a", "b"):
        eager_policy.set_adapter(name)
        expected[name] = eager_policy.act_from_embedding(embeddings, instructions, None)
    assert not np.allclose(expected["a"], expected["b"])
    for active in (None, "a", "b", "a"):
        tiny_policy.set_adapter(active)
        for name in ("b", None, "a"):
            got = tiny_policy.act_with_adapter(name, embeddings, instructions, None)
            assert np.array_equal(got, expected[name]), (active, name)
        assert tiny_policy.active_adapter == active  # acting by name leaves the active one alone
    assert sorted(tiny_policy.serving.traced_parts) == ["encoder", "trunk"]


class _Untraceable(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> dict[str, object]:
        return {"not a tensor": object(), "value": x * 2}


def test_a_module_that_cannot_be_traced_runs_eagerly(caplog):
    forward = TracedForward(_Untraceable(), torch.nn.Identity())
    with caplog.at_level("WARNING", logger="expres.policy"):
        out = forward.encode(torch.ones(2, 3))
    assert torch.equal(out["value"], torch.full((2, 3), 2.0))
    assert "could not be traced" in caplog.text
    assert forward.traced_parts == []
