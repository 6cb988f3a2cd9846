import json
from pathlib import Path

import numpy as np
import pytest
import torch

from expres.services.policy.adaptation import (
    AdaptationCancelled,
    AdaptationConfig,
    adapt,
    score_bc,
    score_bc_per_record,
)
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.records import TrainingBatch, TrainingRecord

from .conftest import random_batches, random_record


def serving_logits(policy: EmbeddedPolicy) -> np.ndarray:
    e = np.eye(policy.embed_dim, dtype=np.float32)[:2]
    with torch.inference_mode():
        out, _ = policy.trunk_forward(policy.checkpoint.model.trunk, e, ["stack the bowls"] * 2, None)
    return out.numpy()


def test_adaptation_lowers_bc_loss_and_saves_a_peft_adapter(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    batches = random_batches(tiny_policy, 6)
    held = [b.anchor for b in batches]
    before_serving = serving_logits(tiny_policy)
    config = AdaptationConfig(
        learning_rate=2e-2, epochs=8, grad_accumulation=2, lora_rank=4, bf16_autocast=False
    )
    seen: list[tuple[int, int]] = []
    result = adapt(
        tiny_policy, batches, config, progress=lambda d, t: seen.append((d, t)), output_dir=tmp_path / "ad"
    )
    assert (result.adapter_dir / "adapter_config.json").is_file()
    assert (result.adapter_dir / "adapter_model.safetensors").is_file()
    peft_config = json.loads((result.adapter_dir / "adapter_config.json").read_text())
    assert peft_config["r"] == 4 and sorted(peft_config["target_modules"]) == ["q_proj", "v_proj"]
    metadata = json.loads((result.adapter_dir / "expres_adapter.json").read_text())
    assert metadata["base_checkpoint_id"] == tiny_policy.checkpoint_id
    assert seen[-1] == (24, 24) and len(seen) == 24  # one report per optimiser step (48 batches / 2)
    m = result.metrics
    assert m["batches"] == 48 and m["optimizer_steps"] == 24
    assert m["triplet_batches"] + m["infonce_batches"] == 48
    assert m["triplet_fraction"] == pytest.approx(m["triplet_batches"] / 48)
    assert m["wall_time_s"] > 0
    assert score_bc(tiny_policy, held, result.adapter_dir) < score_bc(tiny_policy, held) - 0.1
    assert np.array_equal(serving_logits(tiny_policy), before_serving)  # serving trunk untouched


def test_lora_parameters_only_are_trained(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    result = adapt(
        tiny_policy, random_batches(tiny_policy, 2), AdaptationConfig(lora_rank=2), output_dir=tmp_path / "a"
    )
    config = tiny_policy.checkpoint.config.trunk
    per_layer = 2 * (2 * config.d_model * 2)  # q and v, each A (r x d) and B (d x r)
    assert result.metrics["trainable_parameters"] == per_layer * config.n_layers


def test_no_contrastive_and_naive_switch_off_thcl(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    batches = random_batches(tiny_policy, 3)
    for method in ("no_contrastive", "naive"):
        m = adapt(
            tiny_policy, batches, AdaptationConfig(method=method, epochs=1), output_dir=tmp_path / method
        ).metrics
        assert m["contrastive_batches"] == 0 and m["triplet_fraction"] is None and m["thcl_loss"] == []


def test_naive_trains_on_the_anchor_only(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    batches = random_batches(tiny_policy, 2)
    anchors_only = [TrainingBatch(anchor=b.anchor) for b in batches]
    naive = AdaptationConfig(method="naive", epochs=1, bf16_autocast=False, learning_rate=1e-2)
    a = adapt(tiny_policy, batches, naive, output_dir=tmp_path / "a").metrics["loss"]
    b = adapt(tiny_policy, anchors_only, naive, output_dir=tmp_path / "b").metrics["loss"]
    assert a == pytest.approx(b)
    full = adapt(
        tiny_policy, batches, AdaptationConfig(epochs=1, bf16_autocast=False), output_dir=tmp_path / "c"
    )
    assert full.metrics["bc_loss"] != pytest.approx(a)  # retrieved successes enter L_BC in full


def test_failure_anchor_gets_no_bc_and_no_contrastive(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    rng = np.random.default_rng(0)
    batch = TrainingBatch(
        anchor=random_record(tiny_policy, rng, False),
        successes=[random_record(tiny_policy, rng, True)],
        failures=[random_record(tiny_policy, rng, False)],
    )
    m = adapt(tiny_policy, [batch], AdaptationConfig(epochs=1), output_dir=tmp_path / "a").metrics
    assert m["branches"] == ["none"]


def test_cancellation_raises_and_writes_nothing(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    calls = iter([False, False, True])
    with pytest.raises(AdaptationCancelled, match="after 2 of"):
        adapt(
            tiny_policy,
            random_batches(tiny_policy, 4),
            AdaptationConfig(grad_accumulation=1),  # polled before each of 8 optimiser steps
            should_stop=lambda: next(calls),
            output_dir=tmp_path / "x",
        )
    assert not (tmp_path / "x").exists()


def test_invalid_batches_and_configs_are_rejected(tiny_policy: EmbeddedPolicy):
    rng = np.random.default_rng(0)
    good = random_record(tiny_policy, rng, True)
    bad_shape = TrainingRecord(good.embedding[:5], good.instruction, good.action_chunk, True)
    with pytest.raises(ValueError, match=r"batches\[0\].anchor.embedding must have shape"):
        adapt(tiny_policy, [TrainingBatch(anchor=bad_shape)])
    with pytest.raises(ValueError, match=r"batches\[0\].failures holds a record with success=True"):
        adapt(tiny_policy, [TrainingBatch(anchor=good, failures=[good])])
    with pytest.raises(ValueError, match="at least one"):
        adapt(tiny_policy, [])
    with pytest.raises(ValueError, match="method must be one of"):
        AdaptationConfig(method="magic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"unknown adaptation setting\(s\) \['lr'\]"):
        AdaptationConfig().with_overrides({"lr": 1.0})
    with pytest.raises(ValueError, match="not Linear layers"):
        adapt(tiny_policy, [TrainingBatch(anchor=good)], AdaptationConfig(target_modules=("nope",)))


def test_record_from_mapping_validates_fields():
    record = TrainingRecord.from_mapping(
        {
            "embedding": [0.0] * 4,
            "instruction": "a",
            "action_chunk": [[0.0] * 7],
            "success": True,
            "state": [1.0],
        }
    )
    assert record.embedding.shape == (4,) and record.state is not None
    with pytest.raises(ValueError, match="missing field 'success'"):
        TrainingRecord.from_mapping({"embedding": [0.0], "instruction": "a", "action_chunk": [[0.0]]})
    with pytest.raises(ValueError, match="record.success must be a boolean"):
        TrainingRecord.from_mapping(
            {"embedding": [0.0], "instruction": "a", "action_chunk": [[0.0]], "success": 1}
        )


def test_score_bc_needs_successes(tiny_policy: EmbeddedPolicy):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="at least one success"):
        score_bc(tiny_policy, [random_record(tiny_policy, rng, False)])


def test_bf16_autocast_runs_with_fp32_gradients(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    result = adapt(
        tiny_policy,
        random_batches(tiny_policy, 2),
        AdaptationConfig(epochs=1, bf16_autocast=True),
        output_dir=tmp_path / "a",
    )
    assert all(np.isfinite(result.metrics["loss"]))
    from safetensors.torch import load_file

    saved = load_file(str(result.adapter_dir / "adapter_model.safetensors"))
    assert all(t.dtype == torch.float32 for t in saved.values())


def test_a_batch_without_any_success_trains_nothing_and_does_not_crash(
    tiny_policy: EmbeddedPolicy, tmp_path: Path
):
    rng = np.random.default_rng(1)
    failures_only = TrainingBatch(
        anchor=random_record(tiny_policy, rng, False), failures=[random_record(tiny_policy, rng, False)]
    )
    batches = [failures_only, *random_batches(tiny_policy, 1)]
    m = adapt(
        tiny_policy, batches, AdaptationConfig(epochs=1, bf16_autocast=False), output_dir=tmp_path / "a"
    ).metrics
    assert "none" in m["branches"]  # the failures-only batch took no contrastive branch


def test_replay_weight_makes_replay_a_term_beside_the_sites_loss(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    """None: one mean over every success row (replay dilutes the site's data); w: the site's rows (anchor
    and retrieved successes) averaged on their own, plus w times the replayed rows' mean."""
    rng = np.random.default_rng(3)
    site = [random_record(tiny_policy, rng, True) for _ in range(2)]
    replayed = [random_record(tiny_policy, rng, True) for _ in range(3)]
    batch = TrainingBatch(anchor=site[0], successes=[site[1]], replayed=replayed)
    per_record = score_bc_per_record(tiny_policy, [*site, *replayed])  # the base trunk: LoRA starts at 0
    first_bc = {}
    for weight in (None, 0.5):
        config = AdaptationConfig(
            method="no_contrastive", steps=1, grad_accumulation=1, bf16_autocast=False, replay_weight=weight
        )
        first_bc[weight] = adapt(tiny_policy, [batch], config, output_dir=tmp_path / str(weight)).metrics[
            "bc_loss"
        ][0]
    assert first_bc[None] == pytest.approx(per_record.mean(), rel=1e-4)
    assert first_bc[0.5] == pytest.approx(per_record[:2].mean() + 0.5 * per_record[2:].mean(), rel=1e-4)
    with pytest.raises(ValueError, match="replay_weight"):
        AdaptationConfig(replay_weight=-1.0)


def test_distillation_loss_is_the_kl_from_the_teacher():
    from expres.services.policy.trunk import distillation_loss

    g = torch.Generator().manual_seed(0)
    student, teacher = torch.randn(3, 2, 4, 9, generator=g), torch.randn(3, 2, 4, 9, generator=g)
    expected = torch.nn.functional.kl_div(
        student.log_softmax(-1), teacher.log_softmax(-1), log_target=True, reduction="none"
    ).sum(-1)
    per_row = distillation_loss(student, teacher, reduction="none")
    assert torch.allclose(per_row, expected.flatten(1).mean(1), atol=1e-6)
    assert float(distillation_loss(teacher, teacher)) == pytest.approx(0.0, abs=1e-6)
    assert float(distillation_loss(student, teacher)) > 0.01


def test_replay_distillation_keeps_the_replayed_rows_near_the_base(
    tiny_policy: EmbeddedPolicy, tmp_path: Path
):
    """With replay_distill the adapter is pulled towards the base's action distribution on replayed
    rows: it starts at 0 (LoRA starts at the base), and after training the replayed rows' KL from the
    base is far smaller than without the term, while the site's rows still move."""
    from peft import PeftModel

    from expres.services.policy.trunk import distillation_loss

    rng = np.random.default_rng(5)
    replayed = [random_record(tiny_policy, rng, True) for _ in range(4)]
    batches = [
        TrainingBatch(anchor=random_record(tiny_policy, rng, True), replayed=replayed) for _ in range(4)
    ]

    def replay_kl(adapter_dir: Path) -> float:
        base = tiny_policy.fresh_base_trunk().eval()
        adapted = PeftModel.from_pretrained(tiny_policy.fresh_base_trunk(), str(adapter_dir)).eval()
        args = (np.stack([r.embedding for r in replayed]), [r.instruction for r in replayed], None)
        with torch.inference_mode():
            teacher, _ = tiny_policy.trunk_forward(base, *args)
            student, _ = tiny_policy.trunk_forward(adapted, *args)
        return float(distillation_loss(student, teacher))

    kl, metrics = {}, {}
    for weight in (0.0, 20.0):
        config = AdaptationConfig(
            method="no_contrastive",
            learning_rate=2e-2,
            steps=30,
            grad_accumulation=2,
            lora_rank=4,
            bf16_autocast=False,
            replay_distill=weight,
        )
        result = adapt(tiny_policy, batches, config, output_dir=tmp_path / str(weight))
        kl[weight], metrics[weight] = replay_kl(result.adapter_dir), result.metrics
    assert metrics[0.0]["distill_loss"] == []  # off: never computed
    assert metrics[20.0]["distill_loss"][0] == pytest.approx(0.0, abs=1e-6)
    assert kl[20.0] < 0.5 * kl[0.0]
    site = [b.anchor for b in batches]
    assert score_bc(tiny_policy, site, tmp_path / "20.0") < score_bc(
        tiny_policy, site
    )  # the site still learns
    with pytest.raises(ValueError, match="replay_distill"):
        AdaptationConfig(replay_distill=-1.0)


def test_total_loss_is_bc_plus_thcl_plus_replay_distillation(tiny_policy: EmbeddedPolicy, tmp_path: Path):
    """Every logged batch loss is L_BC + lambda * L_THCL + replay_distill * KL: no term drops another."""
    rng = np.random.default_rng(7)
    batches = [
        TrainingBatch(
            anchor=random_record(tiny_policy, rng, True),
            successes=[random_record(tiny_policy, rng, True)],
            failures=[random_record(tiny_policy, rng, False)],
            replayed=[random_record(tiny_policy, rng, True) for _ in range(2)],
        )
        for _ in range(3)
    ]
    config = AdaptationConfig(
        learning_rate=5e-2,
        steps=4,
        grad_accumulation=3,
        lora_rank=4,
        bf16_autocast=False,
        thcl_normalize=True,
        replay_distill=2.0,
    )
    m = adapt(tiny_policy, batches, config, output_dir=tmp_path / "a").metrics
    assert len(m["loss"]) == len(m["thcl_loss"]) == len(m["distill_loss"]) == 12
    assert max(m["distill_loss"][3:]) > 1e-4  # the adapter moved, so the term is live after step 1
    for loss, bc, thcl, distill in zip(
        m["loss"], m["bc_loss"], m["thcl_loss"], m["distill_loss"], strict=True
    ):
        assert loss == pytest.approx(bc + 0.3 * thcl + 2.0 * distill, rel=1e-5, abs=1e-6)
