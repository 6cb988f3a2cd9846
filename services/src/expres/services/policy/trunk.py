"""The trunk g_phi and the binned action head.

Tokens: the stored embedding (as a few tokens), the instruction's sentence embedding, the proprio state
(or a learned "no state" token when the caller has none), and one learned query per future action. A
pre-norm transformer mixes them; each query's output becomes one slice of the penultimate
representation h in R^512 (THCL's h), and the head reads each step's logits from its own slice, so h is
exactly the layer before the logits. Attention projections are `nn.Linear` named q_proj/k_proj/v_proj/
o_proj so PEFT's LoRA targets them by name, as OpenVLA's recipe does.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from expres.services.policy.config import ActionConfig, TrunkConfig


class SelfAttention(nn.Module):
    def __init__(self, d_model: int, n_heads: int) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.o_proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape

        def heads(y: torch.Tensor) -> torch.Tensor:
            return y.view(b, t, self.n_heads, d // self.n_heads).transpose(1, 2)

        mixed = F.scaled_dot_product_attention(
            heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x))
        )
        return self.o_proj(mixed.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    def __init__(self, config: TrunkConfig) -> None:
        super().__init__()
        d = config.d_model
        self.norm1 = nn.LayerNorm(d)
        self.attn = SelfAttention(d, config.n_heads)
        self.norm2 = nn.LayerNorm(d)
        self.fc1 = nn.Linear(d, d * config.mlp_ratio)
        self.fc2 = nn.Linear(d * config.mlp_ratio, d)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.dropout(self.attn(self.norm1(x)))
        return x + self.dropout(self.fc2(F.gelu(self.fc1(self.norm2(x)))))


class ActionTrunk(nn.Module):
    """(embedding, instruction embedding, normalised state | None) -> (logits (B,H,A,bins), h (B,hidden))."""

    def __init__(self, trunk: TrunkConfig, action: ActionConfig, embed_dim: int) -> None:
        super().__init__()
        if trunk.hidden_dim % action.chunk_size:
            raise ValueError(
                f"trunk.hidden_dim ({trunk.hidden_dim}) must be divisible by action.chunk_size "
                f"({action.chunk_size}): each future step owns an equal slice of h"
            )
        self.trunk_config = trunk
        self.action_config = action
        self.embed_dim = embed_dim
        d = trunk.d_model
        self.step_width = trunk.hidden_dim // action.chunk_size
        self.embed_proj = nn.Linear(embed_dim, trunk.embedding_tokens * d)
        self.instruction_proj = nn.Linear(trunk.instruction_dim, d)
        self.state_proj = nn.Linear(trunk.state_dim, d) if trunk.state_dim else None
        self.missing_state = nn.Parameter(torch.zeros(d))
        self.action_queries = nn.Parameter(torch.randn(action.chunk_size, d) * 0.02)
        n_tokens = trunk.embedding_tokens + 2 + action.chunk_size
        self.position = nn.Parameter(torch.randn(n_tokens, d) * 0.02)
        self.blocks = nn.ModuleList(Block(trunk) for _ in range(trunk.n_layers))
        self.norm = nn.LayerNorm(d)
        self.penultimate = nn.Linear(d, self.step_width)
        # One logits map per future step, applied to that step's slice of h (block-diagonal head).
        self.head_weight = nn.Parameter(
            torch.randn(action.chunk_size, self.step_width, action.action_dim * action.n_bins)
            / math.sqrt(self.step_width)
        )
        self.head_bias = nn.Parameter(torch.zeros(action.chunk_size, action.action_dim * action.n_bins))

    def forward(
        self,
        embeddings: torch.Tensor,
        instructions: torch.Tensor,
        states: torch.Tensor | None = None,
        state_present: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b = embeddings.shape[0]
        d = self.trunk_config.d_model
        # Unit-norm embeddings have entries ~1/32; rescale to O(1) so the projection trains at a normal lr.
        embedding_tokens = self.embed_proj(embeddings * math.sqrt(self.embed_dim)).view(b, -1, d)
        instruction_token = self.instruction_proj(instructions * math.sqrt(instructions.shape[-1]))
        state_token = self._state_token(b, states, state_present)
        queries = self.action_queries.unsqueeze(0).expand(b, -1, -1)
        tokens = torch.cat([embedding_tokens, instruction_token[:, None], state_token[:, None], queries], 1)
        x = tokens + self.position
        for block in self.blocks:
            x = block(x)
        step_features = F.gelu(self.penultimate(self.norm(x[:, -self.action_config.chunk_size :])))
        h = step_features.reshape(b, -1)
        logits = torch.einsum("bsw,swk->bsk", step_features, self.head_weight) + self.head_bias
        a = self.action_config
        return logits.view(b, a.chunk_size, a.action_dim, a.n_bins), h

    def _state_token(
        self, b: int, states: torch.Tensor | None, state_present: torch.Tensor | None
    ) -> torch.Tensor:
        missing = self.missing_state.unsqueeze(0).expand(b, -1)
        if self.state_proj is None or states is None:
            return missing
        projected = self.state_proj(states)
        if state_present is None:
            return projected
        return torch.where(state_present[:, None], projected, missing)


def bc_loss(
    logits: torch.Tensor,
    target_bins: torch.Tensor,
    reduction: str = "mean",
    label_sigma: float = 0.0,
    step_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_BC = -log p(a* | o, c): cross-entropy over bins, averaged over steps and dimensions.

    logits (B, H, A, bins), target_bins (B, H, A) int64. reduction "none" gives one value per sample.
    label_sigma > 0: the cross-entropy against a Gaussian over the bins centred on a* (sigma in bins,
    normalised over the bins there are) instead of a* alone. step_weights (H,): a weighted mean over
    the chunk's steps instead of an even one.
    """
    flat = logits.flatten(0, 2).float()  # (B*H*A, bins)
    targets = target_bins.flatten()
    if label_sigma > 0:
        bins = torch.arange(flat.shape[-1], device=flat.device, dtype=torch.float32)
        soft = torch.exp(-0.5 * ((bins[None, :] - targets[:, None].float()) / label_sigma) ** 2)
        soft = soft / soft.sum(-1, keepdim=True)
        per_entry = -(soft * F.log_softmax(flat, -1)).sum(-1)
    else:
        per_entry = F.cross_entropy(flat, targets, reduction="none")
    if step_weights is None:
        per_sample = per_entry.view(target_bins.shape[0], -1).mean(1)
    else:
        per_step = per_entry.view(target_bins.shape[:2] + (-1,)).mean(2)  # (B, H)
        per_sample = (per_step * step_weights).sum(1) / step_weights.sum()
    if reduction == "none":
        return per_sample
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    return per_sample.mean()


def distillation_loss(
    logits: torch.Tensor, teacher_logits: torch.Tensor, reduction: str = "mean"
) -> torch.Tensor:
    """KL(teacher || student) over bins, averaged over steps and dimensions (nats, >= 0).

    logits, teacher_logits (B, H, A, bins); the teacher is a constant (no gradient reaches it).
    reduction "none" gives one value per sample.
    """
    student = F.log_softmax(logits.float(), -1)
    teacher = F.log_softmax(teacher_logits.detach().float(), -1)
    per_entry = (teacher.exp() * (teacher - student)).sum(-1)  # (B, H, A)
    per_sample = per_entry.flatten(1).mean(1)
    if reduction == "none":
        return per_sample
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    return per_sample.mean()
