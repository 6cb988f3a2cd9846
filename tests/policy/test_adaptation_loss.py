"""Each adaptation batch's loss: L_BC + lambda L_THCL, replay distillation, replay and demo weights."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from expres.services.policy import adaptation
from expres.services.policy.adaptation import AdaptationConfig, adapt
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.records import TrainingBatch, TrainingRecord
from expres.services.policy.thcl import THCLConfig
from expres.services.policy.trunk import bc_loss

from .conftest import random_batches, random_record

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


def test_mean_of_is_the_rows_mean_or_a_scalar_zero_on_the_values_device() -> None:
    values = torch.tensor([1.0, 2.0, 4.0])
    assert adaptation._mean_of(values, [0, 2]).item() == 2.5
    zero = adaptation._mean_of(values, [])
    assert zero.shape == () and zero.item() == 0.0
    meta = adaptation._mean_of(torch.ones(3, device="meta"), [])
    assert meta.device.type == "meta" and meta.shape == ()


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


def test_label_sigma_clones_against_a_gaussian_over_the_neighbouring_bins() -> None:
    """label_sigma s: L_BC is the cross-entropy against exp(-(b - a*)^2 / 2 s^2), normalised over the
    bins; so mass one bin from the expert's costs less than mass far from it, which one-bin L_BC cannot
    tell apart."""
    n_bins = 16
    target = torch.tensor([[[5]]])  # (B, H, A)
    near = torch.full((1, 1, 1, n_bins), -10.0)
    near[..., 6] = 10.0
    far = torch.full((1, 1, 1, n_bins), -10.0)
    far[..., 12] = 10.0
    assert float(bc_loss(near, target)) == pytest.approx(float(bc_loss(far, target)))
    assert float(bc_loss(near, target, label_sigma=2.0)) < float(bc_loss(far, target, label_sigma=2.0)) - 3
    logits = torch.randn(2, 3, 4, n_bins, generator=torch.Generator().manual_seed(3))
    targets = torch.randint(0, n_bins, (2, 3, 4), generator=torch.Generator().manual_seed(4))
    bins = torch.arange(n_bins, dtype=torch.float32)
    soft = torch.exp(-0.5 * ((bins - targets[..., None].float()) / 1.5) ** 2)
    soft = soft / soft.sum(-1, keepdim=True)
    expected = -(soft * torch.log_softmax(logits, -1)).sum(-1).mean((1, 2))
    assert torch.allclose(bc_loss(logits, targets, "none", label_sigma=1.5), expected, atol=1e-6)
    # A sigma far below one bin is the one-bin loss.
    assert torch.allclose(
        bc_loss(logits, targets, "none", label_sigma=0.05), bc_loss(logits, targets, "none")
    )


def test_input_noise_perturbs_the_training_forward_by_the_configured_amounts(
    tiny_policy: EmbeddedPolicy,
) -> None:
    """embedding_noise: each embedding moves by about that norm and stays unit length; state_noise: each
    state dimension by that many standard deviations of the job's states; the same seed, the same draw."""
    batches = random_batches(tiny_policy, 6, seed=5)
    assert adaptation.InputNoise.for_job(batches, AdaptationConfig()) is None
    config = AdaptationConfig(embedding_noise=0.2, state_noise=0.5)
    records = [r for b in batches for r in (b.anchor, *b.successes, *b.failures)]
    embeddings = np.stack([r.embedding for r in records])
    states = np.stack([r.state for r in records])
    noise = adaptation.InputNoise.for_job(batches, config)
    assert noise is not None
    noisy = noise.embeddings(embeddings)
    np.testing.assert_allclose(np.linalg.norm(noisy, axis=1), 1.0, rtol=1e-5)
    moved = np.linalg.norm(noisy - embeddings, axis=1)
    assert 0.1 < moved.mean() < 0.3
    shifts = noise.states(states) - states
    np.testing.assert_allclose(shifts.std(0) / states.std(0), 0.5, rtol=0.5)
    again = adaptation.InputNoise.for_job(batches, config)
    assert again is not None
    np.testing.assert_array_equal(again.embeddings(embeddings), noisy)
    only_embeddings = adaptation.InputNoise.for_job(batches, AdaptationConfig(embedding_noise=0.2))
    assert only_embeddings is not None
    np.testing.assert_array_equal(only_embeddings.states(states), states)


def test_the_noise_reaches_training_batches_and_never_the_gates_score(
    tiny_policy: EmbeddedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    batches = random_batches(tiny_policy, 2, seed=9)
    seen: list[np.ndarray] = []
    real_forward = tiny_policy.trunk_forward

    def forward(trunk: Any, embeddings: np.ndarray, *args: Any) -> tuple[torch.Tensor, torch.Tensor]:
        seen.append(np.array(embeddings))
        return real_forward(trunk, embeddings, *args)

    monkeypatch.setattr(tiny_policy, "trunk_forward", forward)
    config = AdaptationConfig(steps=1, grad_accumulation=2, embedding_noise=0.3, bf16_autocast=False)
    result = adapt(tiny_policy, batches, config, output_dir=tmp_path / "adapter")
    stored = {r.embedding.tobytes() for b in batches for r in (b.anchor, *b.successes, *b.failures)}
    (trained,) = seen
    assert not any(row.tobytes() in stored for row in trained)
    seen.clear()
    adaptation.score_bc(tiny_policy, [batches[0].anchor], result.adapter_dir)
    assert seen[0][0].tobytes() == batches[0].anchor.embedding.tobytes()


def test_late_step_weight_weighs_the_chunk_past_the_executed_steps(
    tiny_policy: EmbeddedPolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    """late_step_weight w: L_BC is the mean over the chunk's steps weighted 1 up to the policy's
    execute_steps and w after; w = 0 clones the executed steps alone."""
    logits = torch.randn(3, 4, 2, 8, generator=torch.Generator().manual_seed(5))
    targets = torch.randint(0, 8, (3, 4, 2), generator=torch.Generator().manual_seed(6))
    per_step = torch.stack([bc_loss(logits[:, [h]], targets[:, [h]], "none") for h in range(4)], 1)
    weights = torch.tensor([1.0, 1.0, 0.25, 0.25])
    expected = (per_step * weights).sum(1) / weights.sum()
    assert torch.allclose(bc_loss(logits, targets, "none", step_weights=weights), expected, atol=1e-6)
    assert torch.allclose(
        bc_loss(logits, targets, "none", step_weights=torch.ones(4)), bc_loss(logits, targets, "none")
    )

    rng = np.random.default_rng(8)
    batch = TrainingBatch(anchor=random_record(tiny_policy, rng, True))
    plain = AdaptationConfig(method="naive", steps=1, grad_accumulation=1, bf16_autocast=False)
    executed_only = dataclasses.replace(plain, late_step_weight=0.0)
    model = adaptation._fresh_lora_trunk(tiny_policy, plain)
    with torch.no_grad():
        step_logits, _ = adaptation._forward_records(tiny_policy, model, [batch.anchor])
    target_bins = adaptation._targets(tiny_policy, [batch.anchor])
    executed = tiny_policy.chunk_size // 2
    monkeypatch.setattr(tiny_policy, "execute_steps", executed)
    first = float(bc_loss(step_logits[:, :executed], target_bins[:, :executed]))
    (loss,) = _losses(tiny_policy, [batch], executed_only)
    assert loss == pytest.approx(first, rel=1e-5)
    (everything,) = _losses(tiny_policy, [batch], plain)
    assert everything == pytest.approx(float(bc_loss(step_logits, target_bins)), rel=1e-5)
