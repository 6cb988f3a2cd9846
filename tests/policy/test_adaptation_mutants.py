"""Loss composition of one adaptation step, pinned exactly.

L = L_BC + lambda * L_THCL per batch, with L_THCL on (h of the anchor, h of its first retrieved success,
h of its retrieved failures and nothing else). Spies on the policy's trunk forward and on `thcl_loss`
see the very tensors `adapt` uses, so no internal layout arithmetic is repeated here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import re
import shutil
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from expres.services.policy import adaptation
from expres.services.policy.adaptation import (
    METHODS,
    AdaptationCancelled,
    AdaptationConfig,
    adapt,
    score_bc,
    score_bc_per_record,
)
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.lora import ADAPTER_METADATA_FILE, AdapterError
from expres.services.policy.records import TrainingBatch, TrainingRecord
from expres.services.policy.thcl import THCLConfig
from expres.services.policy.trunk import bc_loss
from tests.support.policy import STATE_DIM, write_lora_adapter

from .conftest import FAST_ADAPTATION, random_batches, random_record

LAMBDA = 0.3


def test_each_batch_loss_is_bc_plus_lambda_thcl_on_the_anchor_its_success_and_its_failures(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    batches = random_batches(tiny_policy, 2, seed=7)  # each: anchor, 3 successes, 2 failures
    # One optimiser step over both batches: one forward. A margin of 1000 keeps every L_THCL on the
    # triplet branch and far from 0, so a lambda of 1 (or 0) instead of 0.3 moves the loss by hundreds.
    config = AdaptationConfig(
        steps=1,
        grad_accumulation=2,
        contrastive_weight=LAMBDA,
        margin=1000.0,
        threshold=1e9,
        bf16_autocast=False,
    )
    forwards: list[tuple[np.ndarray, torch.Tensor, torch.Tensor]] = []
    real_forward = tiny_policy.trunk_forward

    def forward(trunk: Any, embeddings: np.ndarray, *args: Any) -> tuple[torch.Tensor, torch.Tensor]:
        logits, h = real_forward(trunk, embeddings, *args)
        forwards.append((np.array(embeddings), logits.detach().clone(), h.detach().float().clone()))
        return logits, h

    contrastive: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]] = []
    real_thcl = adaptation.thcl_loss

    def thcl(h: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, *args: Any) -> Any:
        out = real_thcl(h, positive, negatives, *args)
        contrastive.append((h.detach(), positive.detach(), negatives.detach(), float(out.loss.item())))
        return out

    monkeypatch.setattr(tiny_policy, "trunk_forward", forward)
    monkeypatch.setattr(adaptation, "thcl_loss", thcl)
    metrics = adapt(tiny_policy, batches, config, output_dir=tmp_path / "adapter").metrics

    ((embeddings, logits, h),) = forwards

    def row(record: Any) -> int:
        (found,) = np.flatnonzero((embeddings == record.embedding).all(axis=1))
        return int(found)

    # Batches in the order the step's forward holds them: the order of the logged losses.
    order = sorted(batches, key=lambda b: row(b.anchor))
    assert len(contrastive) == 2 and metrics["branches"] == ["triplet", "triplet"]
    for position, batch in enumerate(order):
        anchor, positive, negatives, thcl_value = next(
            c for c in contrastive if torch.equal(c[0], h[row(batch.anchor)])
        )
        assert torch.equal(positive, h[row(batch.successes[0])])
        # Exactly the retrieved failures are negatives: no retrieved success among them.
        assert torch.equal(negatives, h[[row(f) for f in batch.failures]])
        assert thcl_value > 100
        successes = [batch.anchor, *batch.successes]
        targets = torch.from_numpy(tiny_policy.target_bins(np.stack([r.action_chunk for r in successes])))
        bc = float(bc_loss(logits[[row(r) for r in successes]], targets).item())
        assert metrics["bc_loss"][position] == pytest.approx(bc, rel=1e-5)
        assert metrics["thcl_loss"][position] == pytest.approx(thcl_value, rel=1e-6)
        assert metrics["loss"][position] == pytest.approx(bc + LAMBDA * thcl_value, rel=1e-5)


# --- AdaptationConfig: every bound at its edge, each error naming its setting -----------------------
def _message(name: str, rule: str, value: Any) -> str:
    return "^" + re.escape(f"{name} must be {rule}, got {value!r}") + "$"


_INVALID = [
    ({"method": "magic"}, "^" + re.escape(f"method must be one of {list(METHODS)}, got 'magic'") + "$"),
    *[
        ({name: value}, _message(name, "an integer >= 1", value))
        for name in ("epochs", "grad_accumulation", "lora_rank", "lora_alpha")
        for value in (0, 2.0)
    ],
    *[
        ({"steps": value}, _message("steps", "an integer in [1, 1000000] or null", value))
        for value in (0, 1_000_001, 2.0)
    ],
    *[({"warmup_steps": value}, _message("warmup_steps", "an integer >= 0", value)) for value in (-1, 1.0)],
    *[({name: 0.0}, _message(name, "> 0", 0.0)) for name in ("learning_rate", "grad_clip_inf")],
    *[({name: -1e-9}, _message(name, ">= 0", -1e-9)) for name in ("weight_decay", "contrastive_weight")],
    *[
        ({"replay_weight": value}, _message("replay_weight", "in [0, 100] or null", value))
        for value in (-0.01, 100.5)
    ],
    *[
        ({"replay_distill": value}, _message("replay_distill", "in [0, 100]", value))
        for value in (-0.01, 100.5)
    ],
    *[({"demo_weight": value}, _message("demo_weight", "in (0, 100]", value)) for value in (0.0, 100.5)],
    ({"target_modules": ()}, r"^target_modules must name at least one module \(e\.g\. q_proj, v_proj\)$"),
    ({"margin": -0.5}, r"^THCL margin \(alpha\) must be >= 0, got -0.5$"),
    ({"temperature": 0.0}, r"^THCL temperature \(tau\) must be > 0, got 0.0$"),
]


@pytest.mark.parametrize(("settings", "message"), _INVALID)
def test_config_rejects_each_first_invalid_value_naming_the_setting(settings: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        AdaptationConfig(**settings)


@pytest.mark.parametrize(
    "settings",
    [
        *[{"method": method} for method in METHODS],
        *[{name: 1} for name in ("epochs", "grad_accumulation", "lora_rank", "lora_alpha")],
        {"steps": None},
        {"steps": 1},
        {"steps": 1_000_000},
        {"warmup_steps": 0},
        *[{name: value} for name in ("learning_rate", "grad_clip_inf") for value in (1e-9, 0.5)],
        *[{name: value} for name in ("weight_decay", "contrastive_weight") for value in (0.0, 0.5)],
        *[{"replay_weight": value} for value in (None, 0.0, 0.5, 100.0)],
        *[{"replay_distill": value} for value in (0.0, 0.5, 100.0)],
        *[{"demo_weight": value} for value in (1e-9, 1.0, 100.0)],
        {"target_modules": ("q_proj",)},
        {"margin": 0.0, "temperature": 1e-6},
    ],
)
def test_config_accepts_each_last_valid_value(settings: dict) -> None:
    config = AdaptationConfig(**settings)
    assert all(getattr(config, name) == value for name, value in settings.items())


def test_with_overrides_applies_known_settings_and_lists_the_valid_ones() -> None:
    base = AdaptationConfig()
    config = base.with_overrides({"learning_rate": 0.01, "target_modules": ["q_proj"]})
    assert config.learning_rate == 0.01 and config.target_modules == ("q_proj",)
    assert base.learning_rate == 2e-5 and base.target_modules == ("q_proj", "v_proj")
    assert base.with_overrides({"epochs": 3}) == dataclasses.replace(base, epochs=3)
    assert base.with_overrides({}) == base
    valid = sorted(f.name for f in dataclasses.fields(AdaptationConfig))
    message = "^" + re.escape(f"unknown adaptation setting(s) ['lr', 'zeta']; valid: {valid}") + "$"
    with pytest.raises(ValueError, match=message):
        base.with_overrides({"zeta": 1, "lr": 1.0, "epochs": 1})


def test_optimizer_steps_and_to_dict() -> None:
    assert AdaptationConfig(epochs=3, grad_accumulation=4).optimizer_steps(5) == 4  # ceil(15 / 4)
    assert AdaptationConfig(epochs=3, grad_accumulation=4).optimizer_steps(4) == 3
    assert AdaptationConfig(steps=7, epochs=3, grad_accumulation=4).optimizer_steps(5) == 7
    config = AdaptationConfig(steps=7)
    assert config.to_dict() == dataclasses.asdict(config) and config.to_dict()["steps"] == 7


# --- the learning-rate schedule and the batch order ----------------------------------------------------
def _lrs(learning_rate: float, warmup: int, total: int) -> list[float]:
    config = AdaptationConfig(learning_rate=learning_rate, warmup_steps=warmup)
    optimizer = SimpleNamespace(param_groups=[{}, {}])
    out = []
    for step in range(total):
        adaptation._set_lr(optimizer, config, step, total)  # type: ignore[arg-type]
        first, second = optimizer.param_groups
        assert set(first) == set(second) == {"lr"} and first["lr"] == second["lr"]
        out.append(first["lr"])
    return out


def test_lr_warms_up_linearly_then_decays_on_a_half_cosine() -> None:
    cos = math.cos
    expected = [1 / 3, 2 / 3, 1.0, 0.5 * (1 + cos(math.pi / 4)), 0.5, 0.5 * (1 + cos(3 * math.pi / 4))]
    assert _lrs(2.0, 2, 6) == pytest.approx([2.0 * v for v in expected], rel=1e-12)
    # No warm-up: cosine from the first step over all steps.
    assert _lrs(1.0, 0, 4) == pytest.approx(
        [1.0, 0.5 * (1 + cos(math.pi / 4)), 0.5, 0.5 * (1 + cos(3 * math.pi / 4))]
    )
    # A warm-up longer than the run stops one step short of its end, which gets the full rate.
    assert _lrs(1.0, 10, 4) == pytest.approx([0.25, 0.5, 0.75, 1.0], rel=1e-12)
    assert _lrs(1.0, 5, 1) == [1.0]


def _stream(n: int, passes: int, seed: int) -> list[int]:
    shuffler, stream = random.Random(seed), []
    for _ in range(passes):
        order = list(range(n))
        shuffler.shuffle(order)
        stream += order
    return stream


def test_step_groups_are_seeded_passes_cut_into_accumulation_groups() -> None:
    # epochs: 2 passes of 5 = 10 indices, groups of 4, the last one short
    config = AdaptationConfig(epochs=2, grad_accumulation=4, seed=3)
    stream = _stream(5, 2, 3)
    groups = adaptation._step_groups(5, config, config.optimizer_steps(5))
    assert groups == [stream[0:4], stream[4:8], stream[8:10]]
    # one epoch of 3 in groups of 2: two steps, the second a single batch
    config = AdaptationConfig(epochs=1, grad_accumulation=2, seed=0)
    assert adaptation._step_groups(3, config, 2) == [_stream(3, 1, 0)[0:2], _stream(3, 1, 0)[2:3]]


def test_step_groups_for_a_step_count_take_as_many_passes_as_needed() -> None:
    config = AdaptationConfig(steps=5, grad_accumulation=2, seed=1)  # 10 indices: 4 passes of 3
    stream = _stream(3, 4, 1)
    assert adaptation._step_groups(3, config, 5) == [stream[i : i + 2] for i in range(0, 10, 2)]


def test_mean_of_is_the_rows_mean_or_a_scalar_zero_on_the_values_device() -> None:
    values = torch.tensor([1.0, 2.0, 4.0])
    assert adaptation._mean_of(values, [0, 2]).item() == 2.5
    zero = adaptation._mean_of(values, [])
    assert zero.shape == () and zero.item() == 0.0
    meta = adaptation._mean_of(torch.ones(3, device="meta"), [])
    assert meta.device.type == "meta" and meta.shape == ()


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


# --- scoring: batching, which records, which adapter ---------------------------------------------------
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


# --- what the trunk is given ---------------------------------------------------------------------------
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


# --- batch validation names the record ----------------------------------------------------------------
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


# --- the adapter written -------------------------------------------------------------------------------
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


# --- the optimiser step --------------------------------------------------------------------------------
def _grads_at_clip(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, Any]]:
    """Spy on the clipping call: its arguments and the gradients it is given."""
    seen: list[dict[str, Any]] = []
    real_clip = torch.nn.utils.clip_grad_norm_

    def clip(parameters: Any, max_norm: float, *args: Any, **kwargs: Any) -> torch.Tensor:
        parameters = list(parameters)
        grads = [p.grad.detach().clone() for p in parameters if p.grad is not None]
        seen.append({"grads": grads, "max_norm": max_norm, "args": args, "kwargs": kwargs})
        return real_clip(parameters, max_norm, *args, **kwargs)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip)
    return seen


def test_accumulated_batches_average_their_gradients(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One batch twice in a step of 2 gives the gradient of that batch alone in a step of 1."""
    (batch,) = random_batches(tiny_policy, 1, seed=21)
    seen = _grads_at_clip(monkeypatch)
    common = {"steps": 1, "learning_rate": 1e-3, "bf16_autocast": False}
    adapt(
        tiny_policy,
        [batch, batch],
        AdaptationConfig(grad_accumulation=2, **common),
        output_dir=tmp_path / "a",
    )
    adapt(tiny_policy, [batch], AdaptationConfig(grad_accumulation=1, **common), output_dir=tmp_path / "b")
    twice, once = seen
    assert len(twice["grads"]) == len(once["grads"]) > 0
    assert max(float(g.abs().max()) for g in once["grads"]) > 0
    for a, b in zip(twice["grads"], once["grads"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)


def test_adamw_and_clipping_get_the_configured_settings(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    optimizers: list[torch.optim.Optimizer] = []
    real_adamw = torch.optim.AdamW

    class SpyAdamW(real_adamw):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            optimizers.append(self)

    monkeypatch.setattr(torch.optim, "AdamW", SpyAdamW)
    seen = _grads_at_clip(monkeypatch)
    config = AdaptationConfig(
        steps=1,
        grad_accumulation=1,
        learning_rate=0.03,
        weight_decay=0.125,
        grad_clip_inf=0.5,
        bf16_autocast=False,
    )
    adapt(tiny_policy, random_batches(tiny_policy, 1), config, output_dir=tmp_path / "a")
    (optimizer,) = optimizers
    assert optimizer.defaults["lr"] == 0.03 and optimizer.defaults["weight_decay"] == 0.125
    params = [p for group in optimizer.param_groups for p in group["params"]]
    assert params and all(p.requires_grad for p in params)
    ((call),) = seen
    assert call["max_norm"] == 0.5
    assert call["args"] == () and call["kwargs"] == {"norm_type": math.inf}


def test_progress_step_losses_cancellation_and_where_the_adapter_goes(
    tiny_policy: EmbeddedPolicy, tmp_path: Path
) -> None:
    config = AdaptationConfig(epochs=1, grad_accumulation=2, learning_rate=1e-3, bf16_autocast=False)
    batches = random_batches(tiny_policy, 3, seed=22)  # steps of 2 and 1 batches
    calls: list[tuple[int, int]] = []
    polls: list[int] = []
    started = time.perf_counter()
    result = adapt(
        tiny_policy,
        batches,
        config,
        progress=lambda done, total: calls.append((done, total)),
        should_stop=lambda: polls.append(1) is None and False,
    )
    elapsed = time.perf_counter() - started
    try:
        assert calls == [(1, 2), (2, 2)] and len(polls) == 2
        losses = result.metrics["loss"]
        assert result.metrics["step_loss"] == pytest.approx([np.mean(losses[:2]), losses[2]], rel=1e-12)
        assert result.metrics["optimizer_steps"] == 2 and result.metrics["batches"] == 3
        assert 0 <= result.metrics["wall_time_s"] <= elapsed
        # No output directory: a fresh temporary one.
        assert result.adapter_dir.parent == Path(tempfile.gettempdir())
        assert result.adapter_dir.name.startswith("expres-adapter-")
        assert (result.adapter_dir / ADAPTER_METADATA_FILE).is_file()
    finally:
        shutil.rmtree(result.adapter_dir, ignore_errors=True)
    answers = iter([False, True])
    with pytest.raises(AdaptationCancelled, match="^adaptation stopped after 1 of 2 optimiser steps$"):
        adapt(tiny_policy, batches, config, should_stop=lambda: next(answers), output_dir=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_thcl_gets_the_configured_alpha_beta_tau_and_normalisation(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    configs: list[Any] = []
    real_thcl = adaptation.thcl_loss

    def thcl(h: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, config: Any) -> Any:
        configs.append(config)
        return real_thcl(h, positive, negatives, config)

    monkeypatch.setattr(adaptation, "thcl_loss", thcl)
    config = AdaptationConfig(
        steps=1,
        grad_accumulation=1,
        margin=0.7,
        threshold=2.0,
        temperature=0.3,
        thcl_normalize=True,
        bf16_autocast=False,
    )
    adapt(tiny_policy, random_batches(tiny_policy, 1), config, output_dir=tmp_path / "a")
    assert configs == [THCLConfig(margin=0.7, threshold=2.0, temperature=0.3, normalize=True)]


@pytest.mark.parametrize(("bf16", "autocast"), [(False, False), (None, False), (True, True)])
def test_the_forward_runs_under_bf16_autocast_only_when_asked_on_cpu(
    tiny_policy: EmbeddedPolicy,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    bf16: bool | None,
    autocast: bool,
) -> None:
    seen: list[tuple[bool, torch.dtype]] = []
    real_forward = tiny_policy.trunk_forward

    def forward(*args: Any) -> tuple[torch.Tensor, torch.Tensor]:
        seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")))
        return real_forward(*args)

    monkeypatch.setattr(tiny_policy, "trunk_forward", forward)
    config = AdaptationConfig(steps=1, grad_accumulation=1, bf16_autocast=bf16)
    adapt(tiny_policy, random_batches(tiny_policy, 1), config, output_dir=tmp_path / "a")
    assert seen == [(autocast, torch.bfloat16)]


def test_each_batch_distills_the_mean_kl_of_its_own_replayed_rows_from_the_base(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The distillation term of a batch is the mean KL(base || adapted) over that batch's replayed rows
    only, with the base read from the same trunk with the adapter off; it enters the loss times
    replay_distill (here 0.5: any weight > 0 switches the term on)."""
    rng = np.random.default_rng(23)
    batches = [
        TrainingBatch(
            anchor=random_record(tiny_policy, rng, True),
            successes=[random_record(tiny_policy, rng, True)],
            replayed=[random_record(tiny_policy, rng, True) for _ in range(n)],
        )
        for n in (1, 2, 3)
    ]
    forwards: list[tuple[np.ndarray, torch.Tensor]] = []
    real_forward = tiny_policy.trunk_forward

    def forward(trunk: Any, embeddings: np.ndarray, *args: Any) -> tuple[torch.Tensor, torch.Tensor]:
        logits, h = real_forward(trunk, embeddings, *args)
        forwards.append((np.array(embeddings), logits.detach().float().clone()))
        return logits, h

    kls: list[torch.Tensor] = []
    real_distill = adaptation.distillation_loss

    def distill(student: torch.Tensor, teacher: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
        out = real_distill(student, teacher, reduction=reduction)
        kls.append(out.detach().clone())
        return out

    monkeypatch.setattr(tiny_policy, "trunk_forward", forward)
    monkeypatch.setattr(adaptation, "distillation_loss", distill)
    config = AdaptationConfig(
        method="no_contrastive",
        steps=2,
        grad_accumulation=3,
        learning_rate=5e-2,
        lora_rank=4,
        bf16_autocast=False,
        replay_distill=0.5,
    )
    metrics = adapt(tiny_policy, batches, config, output_dir=tmp_path / "a").metrics
    assert len(kls) == 2 and len(forwards) == 4  # per step: the training forward, then the teacher's
    (embeddings, _), (teacher_embeddings, teacher) = forwards[2], forwards[3]  # the second step
    base = tiny_policy.fresh_base_trunk().eval()

    def row(record: TrainingRecord) -> int:
        (found,) = np.flatnonzero((embeddings == record.embedding).all(axis=1))
        return int(found)

    order = sorted(batches, key=lambda b: row(b.anchor))  # the order the step logged them in
    replayed = [r for b in order for r in b.replayed]
    np.testing.assert_array_equal(teacher_embeddings, np.stack([r.embedding for r in replayed]))
    with torch.inference_mode():
        base_logits, _ = real_forward(
            base,
            teacher_embeddings,
            [r.instruction for r in replayed],
            np.stack([r.state for r in replayed]),
            np.ones(len(replayed), bool),
        )
    torch.testing.assert_close(teacher, base_logits.float(), rtol=1e-4, atol=1e-5)
    per_row = kls[1]
    assert per_row.shape == (6,) and float(per_row.min()) > 0  # the adapter moved in step 1
    means = [float(chunk.mean()) for chunk in torch.split(per_row, [len(b.replayed) for b in order])]
    assert metrics["distill_loss"][3:] == pytest.approx(means, rel=1e-5)
    for position in range(3, 6):
        expected = metrics["bc_loss"][position] + 0.5 * metrics["distill_loss"][position]
        assert metrics["loss"][position] == pytest.approx(expected, rel=1e-6)


def _losses(policy: EmbeddedPolicy, group: list[TrainingBatch], config: AdaptationConfig) -> list[float]:
    """`_group_losses` of one group on a fresh (zero-update) LoRA trunk: the per-batch losses."""
    model = adaptation._fresh_lora_trunk(policy, config)
    thcl = THCLConfig(config.margin, config.threshold, config.temperature, config.thcl_normalize)
    log: dict[str, list[Any]] = {name: [] for name in ("loss", "bc", "thcl", "branch", "distill")}
    return [
        float(loss.detach()) for loss in adaptation._group_losses(policy, model, group, config, thcl, log)
    ]


def test_naive_clones_the_anchors_alone_whatever_the_batches_carry(tiny_policy: EmbeddedPolicy) -> None:
    """`naive` is the anchors alone: retrieved successes, failures and replayed rows that a batch
    happens to carry change nothing in its loss (replayed rows would otherwise enter L_BC)."""
    rng = np.random.default_rng(31)
    anchor = random_record(tiny_policy, rng, True)
    full = TrainingBatch(
        anchor=anchor,
        successes=[random_record(tiny_policy, rng, True) for _ in range(2)],
        failures=[random_record(tiny_policy, rng, False) for _ in range(2)],
        replayed=[random_record(tiny_policy, rng, True) for _ in range(3)],
    )
    config = AdaptationConfig(method="naive", steps=1, grad_accumulation=1, bf16_autocast=False)
    alone = _losses(tiny_policy, [TrainingBatch(anchor=anchor)], config)
    assert _losses(tiny_policy, [full], config) == pytest.approx(alone, rel=1e-6)
    # ...and the same batch under `full` does use them (the check above can fail).
    with_all = _losses(tiny_policy, [full], dataclasses.replace(config, method="full"))
    assert with_all != pytest.approx(alone, rel=1e-3)


def test_with_replay_weight_each_batch_weighs_its_own_site_rows_and_its_own_replay(
    tiny_policy: EmbeddedPolicy,
) -> None:
    """replay_weight set: a batch's loss = mean L_BC of its own site rows + w * mean of its own replayed
    rows; batches grouped into one forward give the same losses as each alone."""
    rng = np.random.default_rng(37)
    group = [
        TrainingBatch(
            anchor=random_record(tiny_policy, rng, True),
            successes=[random_record(tiny_policy, rng, True) for _ in range(n)],
            replayed=[random_record(tiny_policy, rng, True) for _ in range(2)],
        )
        for n in (1, 3)
    ]
    config = AdaptationConfig(
        method="no_contrastive", steps=1, grad_accumulation=2, replay_weight=1.0, bf16_autocast=False
    )
    together = _losses(tiny_policy, group, config)
    alone = [_losses(tiny_policy, [batch], config)[0] for batch in group]
    assert together == pytest.approx(alone, rel=1e-5)


def test_demo_weight_counts_an_experts_rows_and_batches_above_the_robots(tiny_policy: EmbeddedPolicy) -> None:
    """demo_weight w: a demonstration row weighs w in its batch's L_BC mean, and a batch anchored on a
    demonstration counts w times a robot-anchored one, the step's mean weight staying 1."""
    rng = np.random.default_rng(41)

    def record(demonstration: bool) -> TrainingRecord:
        return dataclasses.replace(random_record(tiny_policy, rng, True), demonstration=demonstration)

    expert, robot = record(True), record(False)
    mixed = TrainingBatch(anchor=expert, successes=[robot])
    plain = AdaptationConfig(method="no_contrastive", steps=1, grad_accumulation=2, bf16_autocast=False)
    weighted = dataclasses.replace(plain, demo_weight=3.0)
    (l_expert,) = _losses(tiny_policy, [TrainingBatch(anchor=expert)], plain)
    (l_robot,) = _losses(tiny_policy, [TrainingBatch(anchor=robot)], plain)
    assert _losses(tiny_policy, [mixed], plain) == pytest.approx([(l_expert + l_robot) / 2], rel=1e-5)
    # One batch alone: its anchor weight is rescaled away, the row weights stay.
    assert _losses(tiny_policy, [mixed], weighted) == pytest.approx([(3 * l_expert + l_robot) / 4], rel=1e-5)
    group = [TrainingBatch(anchor=expert), TrainingBatch(anchor=robot)]
    assert _losses(tiny_policy, group, weighted) == pytest.approx([l_expert * 1.5, l_robot * 0.5], rel=1e-5)
    assert _losses(tiny_policy, group, plain) == pytest.approx([l_expert, l_robot], rel=1e-5)


def test_a_records_source_says_whether_it_is_a_demonstration() -> None:
    row = {"embedding": [1.0, 0.0], "instruction": "x", "action_chunk": [[0.0] * 7], "success": True}
    assert TrainingRecord.from_mapping({**row, "source": "demonstration"}).demonstration
    assert not TrainingRecord.from_mapping({**row, "source": "policy"}).demonstration
    assert not TrainingRecord.from_mapping(row).demonstration
    with pytest.raises(ValueError, match=r"^record.source must be 'demonstration' or 'policy', got 'human'$"):
        TrainingRecord.from_mapping({**row, "source": "human"})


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


def test_adapting_on_nothing_is_refused_with_a_reason(tiny_policy: EmbeddedPolicy, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^adapt needs at least one training batch$"):
        adapt(tiny_policy, [], AdaptationConfig(steps=1), output_dir=tmp_path / "adapter")
