"""Loss composition of one adaptation step, pinned exactly (issue 16: mutants the suite let pass).

L = L_BC + lambda * L_THCL per batch, with L_THCL on (h of the anchor, h of its first retrieved success,
h of its retrieved failures and nothing else). Spies on the policy's trunk forward and on `thcl_loss`
see the very tensors `adapt` uses, so no internal layout arithmetic is repeated here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from services.policy import adaptation
from services.policy.adaptation import AdaptationConfig, adapt
from services.policy.embedded import EmbeddedPolicy
from services.policy.trunk import bc_loss

from .conftest import random_batches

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
