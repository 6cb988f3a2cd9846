import math
import re

import pytest
import torch

from expres.services.policy.thcl import THCLConfig, infonce_loss, thcl_loss, triplet_loss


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


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"margin": 0.0}, None),  # the smallest valid alpha
        ({"margin": -1e-6}, r"THCL margin \(alpha\) must be >= 0, got -1e-06"),
        ({"temperature": 1e-6}, None),
        ({"temperature": 0.0}, r"THCL temperature \(tau\) must be > 0, got 0.0"),
        ({"temperature": -0.5}, r"THCL temperature \(tau\) must be > 0, got -0.5"),
    ],
)
def test_config_bounds_are_exact_and_name_the_setting(settings: dict, message: str | None) -> None:
    if message is None:
        THCLConfig(**settings)
    else:
        with pytest.raises(ValueError, match=f"^{message}$"):
            THCLConfig(**settings)


@pytest.mark.parametrize("negatives", [torch.zeros(0, 2), torch.zeros(2), torch.zeros(1, 2, 1)])
def test_negatives_must_be_k_by_d_with_k_at_least_one(negatives: torch.Tensor) -> None:
    shape = re.escape(str(tuple(negatives.shape)))
    with pytest.raises(ValueError, match=rf"^negatives must have shape \(K >= 1, D\), got {shape}$"):
        thcl_loss(t(0, 0), t(1, 0), negatives)


def test_each_branch_reports_the_triplet_value_and_only_infonce_its_own():
    # triplet: ||(0,0)-(1,0)|| - ||(0,0)-(0,0.8)|| + 0.5 = 0.7 <= 1
    out = thcl_loss(t(0, 0), t(1, 0), torch.stack([t(0, 0.8)]))
    assert (out.branch, out.infonce) == ("triplet", None)
    assert out.triplet == pytest.approx(0.7) and out.loss.item() == pytest.approx(0.7)
    # the hand-computed InfoNCE case above: its value is both the loss and `infonce`
    out = thcl_loss(t(1, 0), t(-1, 0), torch.stack([t(1, 0.5), t(0, 1)]))
    expected = 20.0 + math.log(1 + math.exp(-10) + math.exp(-20))
    assert out.branch == "infonce" and out.triplet == pytest.approx(2.0)
    assert out.infonce == pytest.approx(expected, rel=1e-6)
    assert out.loss.item() == pytest.approx(expected, rel=1e-6)


def test_normalize_scales_each_negative_to_unit_length_on_its_own():
    # (3, 0) and (0, 4) become (1, 0) and (0, 1) (not the matrix over its norm 5).
    # triplet: ||h - h+|| = sqrt 2, ||h - n1|| = 0 -> sqrt 2 + 0.5 > 1 -> InfoNCE
    # logits / tau: h.h+ = 0, h.n1 = 1 -> 10, h.n2 = 0: L = log(1 + e^10 + 1)
    out = thcl_loss(t(1, 0), t(0, 2), torch.stack([t(3, 0), t(0, 4)]), THCLConfig(normalize=True))
    assert out.branch == "infonce"
    assert out.triplet == pytest.approx(math.sqrt(2) + 0.5, rel=1e-6)
    assert out.loss.item() == pytest.approx(math.log(2 + math.exp(10)), rel=1e-6)
