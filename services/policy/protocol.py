"""What the inference service and the trainer need from a policy backend.

The embedded default (`services.policy.embedded.EmbeddedPolicy`) implements it; a hub backend (OpenVLA,
pi0) can implement the same methods without the services changing.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    """A VLA that maps (image, instruction, optional proprio state) to a chunk of future actions."""

    encoder_id: str  # names the embedding space; embeddings from another encoder are not comparable
    checkpoint_id: str
    embed_dim: int
    chunk_size: int
    action_dim: int

    def embed(self, images: np.ndarray) -> np.ndarray:
        """uint8 (B, H, W, 3) of any size -> float32 (B, embed_dim), unit norm."""
        ...

    def act_from_embedding(
        self, embeddings: np.ndarray, instructions: list[str], states: np.ndarray | None
    ) -> np.ndarray:
        """float32 (B, embed_dim) + B instructions + optional (B, S) states -> float32 (B, H, 7)."""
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
