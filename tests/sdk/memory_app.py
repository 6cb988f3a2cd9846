"""The real memory app for the SDK tests: a tiny store (4-D embeddings) in a temporary directory."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from expres.services.memory.config import MemorySettings
from expres.services.memory.main import create_app

DIM = 4
ENCODER = "test-encoder"


def memory_app(data_dir: Path, **settings: Any) -> Any:
    return create_app(MemorySettings(data_dir=data_dir, embedding_dim=DIM, **settings))


def experience(
    embedding: list[float] | np.ndarray,
    *,
    success: bool = True,
    episode: str = "ep-1",
    step: int = 0,
    task: str = "mug",
) -> dict[str, Any]:
    return {
        "instruction": f"do {task}",
        "instruction_tokens": [3, 1, 4],
        "task": task,
        "domain": "target",
        "episode_id": episode,
        "step_index": step,
        "action_chunk": np.full((2, 7), 0.1 * (step + 1)),
        "success": success,
        "source": "policy",
        "embedding": embedding,
        "encoder_id": ENCODER,
    }


def write_adapter(directory: Path, weights: bytes = b"\x00" * 16) -> Path:
    """A PEFT-shaped adapter directory: a JSON config and a minimal valid safetensors file."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "adapter_config.json").write_text(json.dumps({"r": 32, "target_modules": ["q", "v"]}))
    header = json.dumps({"__metadata__": {"format": "pt"}}).encode()
    (directory / "adapter_model.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + weights)
    return directory
