"""Steering a frozen policy with its own verified successes (no weight update).

At a query, the memory's nearest successes of the same command carry the action chunks that worked
from frames like this one. Their chunks become a prior over each action dimension's bins (a smoothed
histogram: each neighbour's bin spreads over its neighbours with a Gaussian of `sigma_bins`), and the
policy's bin distribution is tilted towards it:

    log p'(bin) = log p_policy(bin) + weight * log prior(bin)          per (step h, action dim a)

then decoded as usual (the most likely bin). The prior alone is nearest-neighbour imitation, which
copies a neighbour's chunk whatever the small differences of the scene; the product keeps the policy's
own reading of the frame and lets the neighbours decide between the bins it finds plausible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A prior never rules a bin out completely: the policy can still pick a bin no neighbour used when it
# is confident enough, and log(0) never appears.
PRIOR_FLOOR = 1e-4


@dataclass(frozen=True)
class SteeringPrior:
    """What steers one row of a batch: neighbours' action chunks (raw units) and the prior's weight."""

    chunks: np.ndarray  # float32 (K, H', 7): H' may differ from the policy's H (padded or cut)
    weight: float
    sigma_bins: float = 4.0  # width of each neighbour's bump over the bins
    agreement: float | None = None  # see `agreeing`; None: every neighbour votes


def fit_horizon(chunks: np.ndarray, horizon: int) -> np.ndarray:
    """(K, H', A) -> (K, horizon, A): cut, or the last action repeated (the robot holds its command)."""
    chunks = np.asarray(chunks, dtype=np.float32)
    if chunks.ndim != 3 or chunks.shape[0] < 1 or chunks.shape[1] < 1:
        raise ValueError(f"neighbour chunks must have shape (K >= 1, H >= 1, A), got {chunks.shape}")
    steps = np.minimum(np.arange(horizon), chunks.shape[1] - 1)
    return chunks[:, steps]


def log_prior(bins: np.ndarray, n_bins: int, sigma_bins: float) -> np.ndarray:
    """int (K, H, A) neighbour bins -> float32 (H, A, n_bins) log of the smoothed, floored histogram."""
    if sigma_bins <= 0:
        raise ValueError(f"sigma_bins must be > 0, got {sigma_bins!r}")
    grid = np.arange(n_bins, dtype=np.float32)
    # (K, H, A, n_bins): each neighbour's bump, normalised so every neighbour counts once
    bumps = np.exp(-0.5 * ((grid - bins[..., None].astype(np.float32)) / sigma_bins) ** 2)
    bumps /= bumps.sum(-1, keepdims=True)
    prior = bumps.mean(0)
    prior = (1.0 - PRIOR_FLOOR * n_bins) * prior + PRIOR_FLOOR
    return np.log(prior).astype(np.float32)


def agreeing(normalized: np.ndarray, tolerance: float | None) -> np.ndarray:
    """Indices of the neighbours whose normalised chunk (K, H, A) lies within `tolerance` (mean
    absolute difference) of the neighbours' element-wise median: a neighbour that did something else
    from a similar frame (another grasp, a recovery) does not vote. None keeps every neighbour."""
    count = normalized.shape[0]
    if tolerance is None or count < 3:
        return np.arange(count)
    median = np.median(normalized, axis=0)
    spread = np.abs(normalized - median).mean(axis=(1, 2))
    return np.flatnonzero(spread <= tolerance)


def steer_logits(log_probs: np.ndarray, priors: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(B, H, A, bins) policy log-probabilities + (B, H, A, bins) log priors + (B,) weights -> the
    tilted log-scores (a row with weight 0 is the policy's own)."""
    return log_probs + weights[:, None, None, None] * priors
