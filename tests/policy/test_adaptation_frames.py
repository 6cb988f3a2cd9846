"""Adaptation on frames: `EncoderTraining` trains a copy of the encoder beside the LoRA, the adapter
carries it, and the policy embeds with it only where that adapter acts."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from expres.schemas.jobs import ADAPTER_ENCODER_FILE
from expres.services.policy import adaptation
from expres.services.policy.adaptation import AdaptationConfig, EncoderTraining, adapt
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.lora import ADAPTER_METADATA_FILE, AdapterError
from expres.services.policy.records import TrainingBatch, TrainingRecord, check_record

from .conftest import random_record

FAST = AdaptationConfig(method="naive", learning_rate=5e-2, steps=6, grad_accumulation=2, bf16_autocast=False)


def _frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, 40, 40, 3), dtype=np.uint8)


def _batches_with_frames(policy: EmbeddedPolicy, frames: np.ndarray, seed: int = 0) -> list[TrainingBatch]:
    rng = np.random.default_rng(seed)
    embeddings = policy.embed(frames)
    batches = []
    for i, frame in enumerate(frames):
        record = random_record(policy, rng, True)
        record = TrainingRecord(
            embedding=embeddings[i],
            instruction=record.instruction,
            action_chunk=record.action_chunk,
            success=True,
            state=record.state,
            demonstration=True,
            frame=frame,
        )
        batches.append(TrainingBatch(record))
    return batches


@pytest.fixture
def encoder_adapter(tiny_policy: EmbeddedPolicy, tmp_path: Path) -> Path:
    batches = _batches_with_frames(tiny_policy, _frames(6))
    return adapt(
        tiny_policy, batches, FAST, output_dir=tmp_path / "enc", encoder=EncoderTraining(5e-2)
    ).adapter_dir


def test_the_adapter_carries_its_encoder_and_says_so(encoder_adapter: Path, tiny_policy: EmbeddedPolicy):
    assert (encoder_adapter / ADAPTER_ENCODER_FILE).is_file()
    metadata = json.loads((encoder_adapter / ADAPTER_METADATA_FILE).read_text())
    assert metadata["encoder"]["file"] == ADAPTER_ENCODER_FILE
    assert metadata["encoder"]["training"]["learning_rate"] == 5e-2
    # The adapted encoder is another embedding space than the base's, and the id says which.
    assert metadata["encoder"]["adapted_encoder_id"] != tiny_policy.encoder_id
    assert metadata["encoder_id"] == tiny_policy.encoder_id  # the base it adapts


def test_training_the_encoder_leaves_the_serving_encoder_alone(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    frames = _frames(6)
    before = tiny_policy.embed(frames)
    adapt(
        tiny_policy,
        _batches_with_frames(tiny_policy, frames),
        FAST,
        output_dir=tmp_path / "a",
        encoder=EncoderTraining(5e-2),
    )
    np.testing.assert_array_equal(tiny_policy.embed(frames), before)


def test_a_loaded_encoder_adapter_embeds_with_its_own_encoder_only_where_it_acts(
    encoder_adapter: Path, tiny_policy: EmbeddedPolicy
):
    frames = _frames(3, seed=5)
    base = tiny_policy.embed(frames)
    tiny_policy.load_adapter("site", encoder_adapter)
    assert tiny_policy.adapts_encoder("site")
    own = tiny_policy.embed_for("site", frames)
    assert not np.allclose(own, base, atol=1e-4)  # it learned: another embedding of the same frames
    np.testing.assert_allclose(np.linalg.norm(own, axis=1), 1.0, atol=1e-4)
    np.testing.assert_array_equal(tiny_policy.embed(frames), base)  # the memory's space is untouched
    np.testing.assert_array_equal(tiny_policy.embed_for(None, frames), base)

    tiny_policy.set_adapter("site")
    state = np.zeros(tiny_policy.state_dim, np.float32)
    chunk = tiny_policy.infer({"image": frames[0], "instruction": "put the mug in the bowl", "state": state})
    tiny_policy.set_adapter(None)
    # infer = the adapter's trunk on the adapter's embedding (computed here through the eager trunk).
    with torch.inference_mode():
        tiny_policy.set_adapter("site")
        logits, _ = tiny_policy.trunk_forward(
            tiny_policy.checkpoint.model.trunk, own[:1], ["put the mug in the bowl"], state[None]
        )
        tiny_policy.set_adapter(None)
    np.testing.assert_allclose(chunk, tiny_policy.checkpoint.action_space.decode_logits(logits)[0], atol=1e-5)


def test_acting_from_base_embeddings_with_an_encoder_adapter_is_refused(
    encoder_adapter: Path, tiny_policy: EmbeddedPolicy
):
    tiny_policy.load_adapter("site", encoder_adapter)
    embeddings = tiny_policy.embed(_frames(2))
    tiny_policy.set_adapter("site")
    with pytest.raises(AdapterError, match="adapts the encoder"):
        tiny_policy.act_from_embedding(embeddings, ["put the mug in the bowl"] * 2, None)
    tiny_policy.set_adapter(None)
    tiny_policy.delete_adapter("site")
    with pytest.raises(AdapterError, match="unknown adapter"):
        tiny_policy.adapts_encoder("site")


def test_acting_with_an_encoder_adapter_on_its_own_embeddings_is_infer(
    encoder_adapter: Path, tiny_policy: EmbeddedPolicy
):
    frames = _frames(2, seed=3)
    tiny_policy.load_adapter("site", encoder_adapter)
    instructions = ["put the mug in the bowl"] * 2
    chunks = tiny_policy.act_with_adapter("site", tiny_policy.embed_for("site", frames), instructions, None)
    tiny_policy.set_adapter("site")
    expected = [tiny_policy.infer({"image": f, "instruction": instructions[0]}) for f in frames]
    tiny_policy.set_adapter(None)
    np.testing.assert_allclose(chunks, np.stack(expected), atol=1e-5)


def test_a_trunk_adapter_is_not_an_encoder_adapter(
    two_adapters: tuple[Path, Path], tiny_policy: EmbeddedPolicy
):
    tiny_policy.load_adapter("trunk", two_adapters[0])
    assert not tiny_policy.adapts_encoder("trunk")
    frames = _frames(2)
    np.testing.assert_array_equal(tiny_policy.embed_for("trunk", frames), tiny_policy.embed(frames))


def test_a_broken_encoder_file_loads_nothing(encoder_adapter: Path, tiny_policy: EmbeddedPolicy):
    (encoder_adapter / ADAPTER_ENCODER_FILE).write_bytes(b"not safetensors")
    with pytest.raises(AdapterError, match="not an encoder of this policy"):
        tiny_policy.load_adapter("site", encoder_adapter)
    assert tiny_policy.adapter_names == []  # all of the adapter or none of it


def test_encoder_training_needs_frames(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    rng = np.random.default_rng(0)
    batches = [TrainingBatch(random_record(tiny_policy, rng, True)) for _ in range(4)]
    with pytest.raises(ValueError, match="needs frames"):
        adapt(tiny_policy, batches, FAST, output_dir=tmp_path / "a", encoder=EncoderTraining())


@pytest.mark.parametrize("rate", [0.0, -1e-4, float("nan")])
def test_encoder_learning_rate_must_be_positive(rate: float):
    with pytest.raises(ValueError, match="learning_rate"):
        EncoderTraining(rate)


def test_frames_are_checked_like_serving_images(tiny_policy: EmbeddedPolicy):
    record = random_record(tiny_policy, np.random.default_rng(0), True)
    for frame in (
        np.zeros((40, 40, 3), np.float32),
        np.zeros((40, 40), np.uint8),
        np.zeros((4, 4, 3), np.uint8),
    ):
        bad = TrainingRecord(**{**record.__dict__, "frame": frame})
        with pytest.raises(ValueError, match="r.frame"):
            check_record(bad, tiny_policy.embed_dim, tiny_policy.chunk_size, tiny_policy.action_dim, "r")


def test_each_parameter_group_follows_the_schedule_from_its_own_peak():
    config = AdaptationConfig(learning_rate=1e-3, warmup_steps=0)
    optimizer = SimpleNamespace(param_groups=[{}, {"peak_lr": 1e-4}])
    adaptation._set_lr(optimizer, config, 0, 4)  # type: ignore[arg-type]
    assert [g["lr"] for g in optimizer.param_groups] == [1e-3, 1e-4]
    adaptation._set_lr(optimizer, config, 2, 4)  # type: ignore[arg-type]
    assert optimizer.param_groups[1]["lr"] == pytest.approx(0.5e-4)


def test_the_inference_engine_serves_an_encoder_adapter_with_its_own_encoder(
    encoder_adapter: Path, tiny_policy: EmbeddedPolicy, monkeypatch: pytest.MonkeyPatch
):
    # The engine's rows keep the base encoder's embedding (the memory's), and the adapter's trunk acts
    # on its own encoder's; a row of the base in the same batch is left as it was.
    from expres.services.inference.engine import ActItem, PolicyEngine

    engine = PolicyEngine(tiny_policy, max_batch=4, max_wait_s=0.001)
    engine._load("site-adapter", encoder_adapter)
    name = engine._names["site-adapter"]
    acted: dict[str | None, np.ndarray] = {}
    act_with_adapter = tiny_policy.act_with_adapter

    def spy(adapter, embeddings, *args, **kwargs):  # type: ignore[no-untyped-def]
        acted[adapter] = embeddings
        return act_with_adapter(adapter, embeddings, *args, **kwargs)

    monkeypatch.setattr(tiny_policy, "act_with_adapter", spy)
    frames = _frames(3, seed=9)
    instruction = "put the mug in the bowl"
    items = [
        # Embedded already (a routed first query): its trunk still gets the adapter's own embedding.
        ActItem(frames[0], instruction, None, "site-adapter", tiny_policy.embed(frames[:1])[0]),
        ActItem(frames[1], instruction, None, None),
        ActItem(frames[2], instruction, None, "site-adapter"),
    ]
    results = engine._run_batch(items)
    base = tiny_policy.embed(frames)
    np.testing.assert_allclose(np.stack([r.embedding for r in results]), base, atol=1e-6)
    np.testing.assert_allclose(acted[name], tiny_policy.embed_for(name, frames[[0, 2]]), atol=1e-6)
    assert not np.allclose(acted[name], base[[0, 2]], atol=1e-4)
    np.testing.assert_allclose(acted[None], base[1:2], atol=1e-6)
    own = act_with_adapter(name, acted[name], [instruction] * 2, None)
    np.testing.assert_allclose(np.stack([results[0].chunk, results[2].chunk]), own, atol=1e-5)
    assert [r.adapter_id for r in results] == ["site-adapter", None, "site-adapter"]
