"""What an adaptation run leaves: its metrics, the adapter's LoRA settings and metadata, warm starts."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest
import torch

from expres.services.policy import adaptation
from expres.services.policy.adaptation import AdaptationConfig, adapt, score_bc
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.lora import ADAPTER_METADATA_FILE

from .conftest import FAST_ADAPTATION, random_batches


def test_metrics_summarise_the_log_exactly() -> None:
    log = {
        "loss": [float(i) for i in range(10)],
        "bc": [0.5] * 4,
        "thcl": [0.25, 0.75],
        "distill": [float(i) for i in range(10, 20)],
        "branch": ["triplet", "none", "infonce", "triplet"],
        "step_loss": [1.5, 2.5],
    }
    trainable = [torch.nn.Parameter(torch.zeros(2, 3)), torch.nn.Parameter(torch.zeros(4))]
    config = AdaptationConfig(method="no_replay")
    metrics = adaptation._metrics(log, 2, trainable, 1.25, config)
    assert metrics == {
        "method": "no_replay",
        "batches": 4,
        "optimizer_steps": 2,
        "trainable_parameters": 10,
        "loss": log["loss"],
        "bc_loss": log["bc"],
        "thcl_loss": log["thcl"],
        "distill_loss": log["distill"],
        "step_loss": log["step_loss"],
        "branches": log["branch"],
        "triplet_batches": 2,
        "infonce_batches": 1,
        "contrastive_batches": 3,
        "triplet_fraction": pytest.approx(2 / 3),
        "final_loss": pytest.approx(5.5),  # mean of the last 8 losses, 2..9
        "final_distill_loss": pytest.approx(15.5),  # 12..19
        "wall_time_s": 1.25,
    }
    quiet = adaptation._metrics({**log, "branch": ["none", "none"], "distill": []}, 1, [], 0.0, config)
    assert quiet["triplet_fraction"] is None and quiet["final_distill_loss"] is None
    assert quiet["contrastive_batches"] == 0 and quiet["trainable_parameters"] == 0


def test_the_saved_adapter_holds_the_lora_settings_and_plain_metrics(
    tiny_policy: EmbeddedPolicy, tmp_path: Path
) -> None:
    config = AdaptationConfig(
        steps=1,
        grad_accumulation=1,
        lora_rank=3,
        lora_alpha=5,
        lora_dropout=0.25,
        target_modules=("v_proj",),
        bf16_autocast=False,
    )
    directory = tmp_path / "nested" / "adapter"  # parents are created
    result = adapt(tiny_policy, random_batches(tiny_policy, 1), config, output_dir=directory)
    lora = json.loads((directory / "adapter_config.json").read_text())
    assert (lora["r"], lora["lora_alpha"], lora["lora_dropout"]) == (3, 5, 0.25)
    assert lora["target_modules"] == ["v_proj"] and lora["init_lora_weights"] == "gaussian"
    text = (directory / ADAPTER_METADATA_FILE).read_text()
    metadata = json.loads(text)
    assert text == json.dumps(metadata, indent=2) + "\n"
    assert metadata["base_checkpoint_id"] == tiny_policy.checkpoint_id
    assert metadata["encoder_id"] == tiny_policy.encoder_id
    assert metadata["adaptation"] == json.loads(json.dumps(config.to_dict()))
    scalars = {k: v for k, v in result.metrics.items() if not isinstance(v, list)}
    assert metadata["metrics"] == json.loads(json.dumps(scalars)) and "optimizer_steps" in metadata["metrics"]
    # LoRA on v_proj only, rank 3: A (3 x d) and B (d x 3) per layer.
    d_model, layers = 32, 2
    assert result.metrics["trainable_parameters"] == layers * 2 * 3 * d_model
    # An existing directory is written into.
    again = adapt(tiny_policy, random_batches(tiny_policy, 1), config, output_dir=directory)
    assert again.adapter_dir == directory


def test_unknown_target_modules_list_the_linear_layers(tiny_policy: EmbeddedPolicy) -> None:
    names = sorted(
        {
            n.rsplit(".", 1)[-1]
            for n, m in tiny_policy.fresh_base_trunk().named_modules()
            if isinstance(m, torch.nn.Linear)
        }
    )
    message = (
        "^"
        + re.escape(f"target_modules ['nope'] are not Linear layers of the trunk; choose from {names}")
        + "$"
    )
    with pytest.raises(ValueError, match=message):
        adapt(
            tiny_policy, random_batches(tiny_policy, 1), AdaptationConfig(target_modules=("q_proj", "nope"))
        )


def test_a_warm_start_begins_where_the_given_adapter_ends(
    tiny_policy: EmbeddedPolicy, tmp_path: Path
) -> None:
    batches = random_batches(tiny_policy, 6, seed=5)
    records = [r for b in batches for r in b.records if r.success]
    trained = adapt(tiny_policy, batches, FAST_ADAPTATION, output_dir=tmp_path / "first").adapter_dir
    # One step at a vanishing learning rate: a warm start keeps the first adapter's behaviour, a fresh
    # LoRA (B = 0) the base's.
    still = dataclasses.replace(FAST_ADAPTATION, learning_rate=1e-12, steps=1)
    warm = adapt(
        tiny_policy, batches, still, output_dir=tmp_path / "warm", init_adapter_dir=trained
    ).adapter_dir
    fresh = adapt(tiny_policy, batches, still, output_dir=tmp_path / "fresh").adapter_dir
    first_bc = score_bc(tiny_policy, records, trained)
    assert score_bc(tiny_policy, records, warm) == pytest.approx(first_bc, rel=1e-4)
    assert score_bc(tiny_policy, records, fresh) == pytest.approx(score_bc(tiny_policy, records), rel=1e-4)
    assert abs(first_bc - score_bc(tiny_policy, records)) > 1e-3  # the check above can fail
    other_rank = dataclasses.replace(still, lora_rank=8)
    with pytest.raises(ValueError, match=r"cannot warm-start from first: its LoRA r differ"):
        adapt(tiny_policy, batches, other_rank, output_dir=tmp_path / "x", init_adapter_dir=trained)
