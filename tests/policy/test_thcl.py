import math

import pytest
import torch

from services.policy.thcl import THCLConfig, infonce_loss, thcl_loss, triplet_loss


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)


def test_triplet_branch_zero_when_negative_is_far():
    # ||h - h+|| = 5, ||h - h-|| = 10: max(0, 5 - 10 + 0.5) = 0
    out = thcl_loss(t(0, 0), t(3, 4), torch.stack([t(6, 8)]))
    assert out.branch == "triplet"
    assert out.loss.item() == pytest.approx(0.0)
    assert out.infonce is None


def test_triplet_branch_at_the_threshold_is_inclusive():
    # 1 - 0.5 + 0.5 = 1.0 = beta: the paper's "<= beta" keeps the triplet
    out = thcl_loss(t(0, 0), t(1, 0), torch.stack([t(0, 0.5)]))
    assert out.branch == "triplet"
    assert out.loss.item() == pytest.approx(1.0)


def test_infonce_branch_matches_hand_computation():
    # triplet: ||(1,0)-(-1,0)|| - ||(1,0)-(1,0.5)|| + 0.5 = 2 - 0.5 + 0.5 = 2 > 1  -> InfoNCE
    # logits /tau: h.h+ = -1 -> -10, h.n1 = 1 -> 10, h.n2 = 0 -> 0
    # L = -(-10) + log(e^-10 + e^10 + e^0) = 20 + log(1 + e^-10 + e^-20)
    out = thcl_loss(t(1, 0), t(-1, 0), torch.stack([t(1, 0.5), t(0, 1)]))
    assert out.branch == "infonce"
    assert out.triplet == pytest.approx(2.0)
    expected = 20.0 + math.log(1 + math.exp(-10) + math.exp(-20))
    assert out.loss.item() == pytest.approx(expected, rel=1e-6)


def test_triplet_uses_first_negative_only_and_infonce_all():
    h, pos = t(0, 0), t(1, 0)
    near, far = t(0, 0.2), t(0, 100)
    assert triplet_loss(h, pos, near, 0.5).item() == pytest.approx(1.0 - 0.2 + 0.5)
    assert thcl_loss(h, pos, torch.stack([far, near])).loss.item() == pytest.approx(0.0)


def test_infonce_is_stable_for_huge_logits():
    h, pos, neg = t(100, 0), t(-100, 0), torch.stack([t(100, 0)])
    value = infonce_loss(h, pos, neg, temperature=0.1)
    assert torch.isfinite(value)
    assert value.item() == pytest.approx(2e5, rel=1e-6)  # logits -1e5 and +1e5


def test_threshold_and_margin_are_configurable():
    config = THCLConfig(margin=0.0, threshold=0.1, temperature=1.0)
    out = thcl_loss(t(0, 0), t(1, 0), torch.stack([t(0, 0.5)]), config)  # triplet 0.5 > 0.1
    assert out.branch == "infonce"
    # logits: h = 0 so all zero -> log(1 + K) with K = 1
    assert out.loss.item() == pytest.approx(math.log(2.0))


def test_gradients_flow_through_both_branches():
    for positive in (t(1, 0), t(-1, 0)):
        h = t(1, 0).requires_grad_()
        out = thcl_loss(h, positive, torch.stack([t(1, 0.5), t(0, 1)]))
        out.loss.backward()
        assert h.grad is not None and torch.isfinite(h.grad).all()


def test_bad_configs_and_shapes_are_rejected():
    with pytest.raises(ValueError, match="temperature"):
        THCLConfig(temperature=0.0)
    with pytest.raises(ValueError, match="margin"):
        THCLConfig(margin=-1.0)
    with pytest.raises(ValueError, match="negatives"):
        thcl_loss(t(0, 0), t(1, 0), torch.zeros(0, 2))


def test_normalized_thcl_is_scale_free_and_bounded():
    # The same directions at norm 100: raw InfoNCE costs 2e5 nats, normalised it is the unit case.
    h, pos, neg = t(100, 0), t(-100, 0), torch.stack([t(100, 0)])
    config = THCLConfig(normalize=True)
    big = thcl_loss(h, pos, neg, config)
    unit = thcl_loss(h / 100, pos / 100, neg / 100, config)
    assert big.branch == unit.branch == "infonce"
    assert big.loss.item() == pytest.approx(unit.loss.item(), rel=1e-6)
    # logits h.h+ / tau = -10 and h.h- / tau = 10: 20 + log(1 + e^-20)
    assert big.loss.item() == pytest.approx(20.0 + math.log(1 + math.exp(-20)), rel=1e-6)
    # triplet on unit vectors: ||h - h+|| = 2, ||h - h-|| = 0 -> 2 + 0.5
    assert big.triplet == pytest.approx(2.5)
    assert thcl_loss(h, pos, neg).loss.item() == pytest.approx(2e5, rel=1e-6)
