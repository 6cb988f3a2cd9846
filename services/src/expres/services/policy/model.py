"""The whole network (encoder + trunk) and the statistics that turn its bins into robot actions."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from expres.services.policy.action_tokenizer import ActionTokenizer
from expres.services.policy.config import PolicyConfig
from expres.services.policy.encoder import FusedVisionEncoder
from expres.services.policy.normalization import ActionNormalizer, StateNormalizer
from expres.services.policy.steering import SteeringPrior, agreeing, fit_horizon, log_prior, steer_logits
from expres.services.policy.trunk import ActionTrunk


class VLAModel(nn.Module):
    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config.validate()
        self.encoder = FusedVisionEncoder(config.encoder)
        self.trunk = ActionTrunk(config.trunk, config.action, config.encoder.embed_dim)


@dataclass(frozen=True)
class ActionSpace:
    """Everything needed to go between raw action chunks and the head's bins."""

    normalizer: ActionNormalizer
    tokenizer: ActionTokenizer
    state_normalizer: StateNormalizer | None

    def target_bins(self, action_chunks: np.ndarray) -> np.ndarray:
        """Raw (..., H, A) -> int64 bins (..., H, A)."""
        return self.tokenizer.encode(self.normalizer.normalize(action_chunks))

    def decode_logits(self, logits: torch.Tensor) -> np.ndarray:
        """(B, H, A, bins) -> raw float32 (B, H, A): the most likely bin's centre, de-normalised."""
        bins = logits.argmax(-1).cpu().numpy()
        return self.normalizer.denormalize(self.tokenizer.decode(bins))

    def decode_steered(self, logits: torch.Tensor, priors: Sequence[SteeringPrior | None]) -> np.ndarray:
        """`decode_logits` with each row's bin distribution tilted towards its prior (`steering`);
        a row without one decodes as the policy's own."""
        log_probs = torch.log_softmax(logits.float(), dim=-1).cpu().numpy()  # (B, H, A, bins)
        batch, horizon, _, n_bins = log_probs.shape
        if len(priors) != batch:
            raise ValueError(f"{len(priors)} steering priors for a batch of {batch} rows")
        tilt = np.zeros_like(log_probs)
        weights = np.zeros(batch, dtype=np.float32)
        for row, prior in enumerate(priors):
            if prior is None or prior.weight <= 0:
                continue
            normalized = self.normalizer.normalize(fit_horizon(prior.chunks, horizon))
            voters = agreeing(normalized, prior.agreement)
            if len(voters) == 0:
                continue
            tilt[row] = log_prior(self.tokenizer.encode(normalized[voters]), n_bins, prior.sigma_bins)
            weights[row] = prior.weight
        bins = steer_logits(log_probs, tilt, weights).argmax(-1)
        return self.normalizer.denormalize(self.tokenizer.decode(bins))

    def normalized_states(self, states: np.ndarray | None, batch: int) -> np.ndarray | None:
        if states is None or self.state_normalizer is None:
            return None
        states = np.asarray(states, dtype=np.float32)
        if states.shape != (batch, self.state_normalizer.dim):
            raise ValueError(
                f"states must have shape ({batch}, {self.state_normalizer.dim}), got {states.shape}"
            )
        return self.state_normalizer.normalize(states)
