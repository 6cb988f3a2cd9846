"""Steering by stored successes, on the policy side: the prior over bins and how it tilts the policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from expres.services.policy.steering import (
    PRIOR_FLOOR,
    SteeringPrior,
    agreeing,
    fit_horizon,
    log_prior,
    steer_logits,
)
from tests.support.policy import tiny_action_space


def test_the_prior_is_a_distribution_peaked_at_the_neighbours_bins() -> None:
    bins = np.array([[[10, 200]], [[12, 200]]])  # K=2, H=1, A=2
    prior = np.exp(log_prior(bins, n_bins=256, sigma_bins=2.0))
    assert prior.shape == (1, 2, 256)
    assert np.allclose(prior.sum(-1), 1.0, atol=1e-5)
    assert prior[0, 0].argmax() == 11  # between the two neighbours
    assert prior[0, 1].argmax() == 200
    assert prior.min() >= PRIOR_FLOOR * 0.99  # no bin is ruled out
    with pytest.raises(ValueError, match="sigma_bins"):
        log_prior(bins, 256, 0.0)


def test_fit_horizon_cuts_or_holds_the_last_action() -> None:
    chunks = np.arange(2 * 3 * 1, dtype=np.float32).reshape(2, 3, 1)
    assert fit_horizon(chunks, 2).shape == (2, 2, 1)
    held = fit_horizon(chunks, 5)
    assert held[0, :, 0].tolist() == [0, 1, 2, 2, 2]


def test_agreement_drops_the_neighbour_that_did_something_else() -> None:
    close = np.zeros((4, 2, 3), np.float32)
    outlier = np.full((1, 2, 3), 0.8, np.float32)
    chunks = np.concatenate([close, outlier])
    assert agreeing(chunks, 0.1).tolist() == [0, 1, 2, 3]
    assert agreeing(chunks, None).tolist() == [0, 1, 2, 3, 4]


def test_weight_zero_is_the_policy_and_a_strong_prior_wins_a_close_call() -> None:
    log_probs = np.log(np.array([[[[0.5, 0.45, 0.05]]]], np.float32))  # B=1, H=1, A=1, 3 bins
    prior = np.log(np.array([[[[0.01, 0.98, 0.01]]]], np.float32))
    assert steer_logits(log_probs, prior, np.array([0.0], np.float32)).argmax(-1).item() == 0
    assert steer_logits(log_probs, prior, np.array([1.0], np.float32)).argmax(-1).item() == 1


def test_decode_steered_moves_each_row_towards_its_own_neighbours_only() -> None:
    space = tiny_action_space()
    n_bins = space.tokenizer.n_bins
    logits = torch.zeros(2, 3, 7, n_bins)  # a policy with no preference at all
    logits[..., n_bins // 2] = 0.5  # ... but a mild one for the middle bin
    plain = space.decode_logits(logits)
    wanted = space.normalizer.denormalize(np.full((3, 7), 0.6, np.float32))
    steered = space.decode_steered(logits, [SteeringPrior(wanted[None], weight=3.0), None])
    assert np.allclose(steered[1], plain[1])  # no prior: the policy's own
    centre = space.normalizer.normalize(steered[0])[:, :6]  # the gripper decodes to open or closed
    assert np.allclose(centre, 0.6, atol=2 * space.tokenizer.bin_width)
    assert not np.allclose(space.normalizer.normalize(plain[0])[:, :6], 0.6, atol=0.2)
    # A weight too small to overcome the policy's preference changes nothing.
    weak = space.decode_steered(logits, [SteeringPrior(wanted[None], weight=0.01), None])
    assert np.allclose(weak, plain)
    with pytest.raises(ValueError, match="2 rows"):
        space.decode_steered(logits, [None])
