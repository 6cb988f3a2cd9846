"""What the inference service and the trainer need from a policy backend: the two seams.

- `Policy`: serving (embed, act from an embedding, dimensions, the receding horizon, adapter verbs); the
  inference service is typed on it.
- `AdaptablePolicy`: a `Policy` the trainer can adapt from stored embeddings (a trainable copy of the
  base trunk, its forward to logits and h, the targets of L_BC); the trainer and `adaptation` are typed
  on it.

The embedded default (`expres.services.policy.embedded.EmbeddedPolicy`) implements both; a hub backend (OpenVLA,
pi0) implements the same methods without the services changing. `tests/support/pooled_policy.py` is a
second, tiny implementation that runs through the inference service and the trainer in the tests.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import torch

    from expres.services.policy.steering import SteeringPrior


@runtime_checkable
class Policy(Protocol):
    """A VLA that maps (image, instruction, optional proprio state) to a chunk of future actions."""

    encoder_id: str  # names the embedding space; embeddings from another encoder are not comparable
    checkpoint_id: str
    embed_dim: int
    chunk_size: int  # H, actions per chunk
    action_dim: int
    state_dim: int  # proprio state length; 0: the policy takes none
    execute_steps: int  # actions of a chunk to execute before asking again (receding horizon)

    def embed(self, images: np.ndarray) -> np.ndarray:
        """uint8 (B, H, W, 3) of any size -> float32 (B, embed_dim), unit norm."""
        ...

    def encoder_frames(self, images: np.ndarray) -> np.ndarray:
        """uint8 (B, H, W, 3) of any size -> uint8 (B, S, S, 3): the frames as the encoder takes them,
        which the memory keeps beside their embeddings for an adaptation that trains the encoder."""
        ...

    def embed_for(self, adapter: str | None, images: np.ndarray) -> np.ndarray:
        """The embeddings the loaded adapter `adapter` acts on: its own encoder's when it adapts the
        encoder (`adapts_encoder`), `embed`'s otherwise (None: the base)."""
        ...

    def adapts_encoder(self, adapter: str) -> bool:
        """Whether the loaded adapter `adapter` brings its own encoder (the memory stays in `embed`'s)."""
        ...

    def act_from_embedding(
        self, embeddings: np.ndarray, instructions: list[str], states: np.ndarray | None
    ) -> np.ndarray:
        """float32 (B, embed_dim) + B instructions + optional (B, S) states -> float32 (B, H, 7)."""
        ...

    def act_with_adapter(
        self,
        adapter: str | None,
        embeddings: np.ndarray,
        instructions: list[str],
        states: np.ndarray | None,
        priors: Sequence[SteeringPrior | None] | None = None,
    ) -> np.ndarray:
        """`act_from_embedding` computed with the loaded adapter `adapter` (None: the base), whichever
        one is active: threads may act with different adapters at once (a batch of several sites).
        `embeddings` are `embed_for(adapter, ...)`'s.
        `priors` (one per row, None for a row left alone) steer rows towards neighbours' chunks
        (`expres.services.policy.steering`)."""
        ...

    def infer(self, observation: Mapping[str, Any]) -> np.ndarray:
        """{"image", "instruction", optional "state"} -> float32 (H, 7) de-normalised action chunk."""
        ...

    def tokenize(self, instruction: str) -> list[int]: ...

    @property
    def adaptation_defaults(self) -> dict[str, Any]:
        """Adaptation hyper-parameters tuned for this model ({}: the paper's recipe)."""
        ...

    def reset(self) -> None:
        """Forget per-episode state (the embedded policy keeps none; a recurrent backend would)."""
        ...

    @property
    def adapter_names(self) -> list[str]: ...

    @property
    def active_adapter(self) -> str | None: ...

    def load_adapter(self, name: str, directory: Path) -> None: ...

    def set_adapter(self, name: str | None) -> None: ...

    def delete_adapter(self, name: str) -> None: ...


@runtime_checkable
class AdaptablePolicy(Policy, Protocol):
    """A policy the trainer adapts with LoRA from stored embeddings (paper 4.1: no pixels, no encoder)."""

    @property
    def device(self) -> torch.device: ...

    def fresh_base_trunk(self) -> torch.nn.Module:
        """A private, trainable copy of the base trunk (no adapters); the serving one is untouched. LoRA
        wraps it by module name (`target_modules`), so its linear layers are what adapters can target."""
        ...

    def trunk_forward(
        self,
        trunk: torch.nn.Module,
        embeddings: np.ndarray,
        instructions: Sequence[str],
        states: np.ndarray | None,
        state_present: np.ndarray | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run `trunk` (a fresh copy, with or without LoRA) on (B, embed_dim) embeddings ->
        (logits (B, H, action_dim, n_bins), h (B, D): the penultimate representation THCL uses)."""
        ...

    def target_bins(self, chunks: np.ndarray) -> np.ndarray:
        """float32 (B, H, action_dim) action chunks -> int64 (B, H, action_dim) bins: L_BC's targets."""
        ...


@runtime_checkable
class FrameAdaptablePolicy(AdaptablePolicy, Protocol):
    """An `AdaptablePolicy` whose encoder an adaptation can train too, from the records' frames."""

    def fresh_base_encoder(self) -> torch.nn.Module:
        """A private, trainable copy of the base encoder; the serving one is untouched."""
        ...

    def frame_pixels(self, frames: np.ndarray) -> torch.Tensor:
        """uint8 (B, H, W, 3) frames -> float (B, 3, S, S) in [0, 1]: the encoder's input, as `embed` makes it."""
        ...

    def trunk_forward(
        self,
        trunk: torch.nn.Module,
        embeddings: np.ndarray | torch.Tensor,
        instructions: Sequence[str],
        states: np.ndarray | None,
        state_present: np.ndarray | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`AdaptablePolicy.trunk_forward`; a tensor of embeddings keeps its graph (the encoder's gradient)."""
        ...
