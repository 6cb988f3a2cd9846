"""Thresholded Hybrid Contrastive Loss (paper section 4.4), exactly as specified.

L_THCL  = L_triplet                 if L_triplet <= beta
          L_InfoNCE                 otherwise
L_triplet = max(0, ||h - h+||_2 - ||h - h-||_2 + alpha)          (one positive, one negative)
L_InfoNCE = -log exp(h.h+/tau) / (exp(h.h+/tau) + sum_i exp(h.h-_i/tau))   (K = |R_f| negatives)

Defaults alpha = 0.5, beta = 1.0, tau = 0.1. h is the trunk's unnormalised penultimate representation,
so dot products / tau can be large: InfoNCE is computed with log-sum-exp, never with exp directly.
The triplet uses the first negative (the retrieval order puts the most relevant first); InfoNCE uses all.

`normalize=True` first scales h, h+ and h- to unit length (distances and dot products of directions).
On a small trunk whose h has a norm of tens, h.h+/tau reaches thousands: an InfoNCE batch then costs
hundreds of nats while behaviour cloning costs ~2, and the contrastive gradient swamps the imitation
one (measured: steps with losses of 20-500 in a `full` adaptation). On unit vectors alpha = 0.5 and
tau = 0.1 have their usual contrastive-learning scale and the loss stays O(1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

Branch = Literal["triplet", "infonce"]


@dataclass(frozen=True)
class THCLConfig:
    margin: float = 0.5  # alpha
    threshold: float = 1.0  # beta
    temperature: float = 0.1  # tau
    normalize: bool = False  # unit-length h before both losses (module docstring)

    def __post_init__(self) -> None:
        if self.margin < 0:
            raise ValueError(f"THCL margin (alpha) must be >= 0, got {self.margin}")
        if self.temperature <= 0:
            raise ValueError(f"THCL temperature (tau) must be > 0, got {self.temperature}")


@dataclass(frozen=True)
class THCLOutput:
    loss: torch.Tensor  # scalar, differentiable
    branch: Branch
    triplet: float  # value of L_triplet, whichever branch was taken
    infonce: float | None  # value of L_InfoNCE when that branch was taken


def triplet_loss(
    h: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, margin: float
) -> torch.Tensor:
    """All (D,) -> scalar max(0, ||h - h+|| - ||h - h-|| + margin)."""
    return torch.clamp(
        torch.linalg.vector_norm(h - positive) - torch.linalg.vector_norm(h - negative) + margin, min=0
    )


def infonce_loss(
    h: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, temperature: float
) -> torch.Tensor:
    """h (D,), positive (D,), negatives (K, D) -> scalar; stable for any logit magnitude."""
    logits = torch.cat([(h * positive).sum().view(1), negatives @ h]) / temperature
    return torch.logsumexp(logits, dim=0) - logits[0]


def thcl_loss(
    h: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, config: THCLConfig | None = None
) -> THCLOutput:
    """h (D,) anchor, positive (D,) one retrieved success, negatives (K, D) retrieved failures, K >= 1."""
    config = config or THCLConfig()
    if negatives.dim() != 2 or negatives.shape[0] < 1:
        raise ValueError(f"negatives must have shape (K >= 1, D), got {tuple(negatives.shape)}")
    if config.normalize:
        h, positive, negatives = (
            torch.nn.functional.normalize(x.float(), dim=-1) for x in (h, positive, negatives)
        )
    triplet = triplet_loss(h.float(), positive.float(), negatives[0].float(), config.margin)
    if triplet.item() <= config.threshold:
        return THCLOutput(loss=triplet, branch="triplet", triplet=float(triplet.item()), infonce=None)
    infonce = infonce_loss(h.float(), positive.float(), negatives.float(), config.temperature)
    return THCLOutput(
        loss=infonce, branch="infonce", triplet=float(triplet.item()), infonce=float(infonce.item())
    )
