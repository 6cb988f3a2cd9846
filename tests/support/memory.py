"""The real memory app and what the tests store in it: the app in a temporary directory (in-process, or
behind an async SDK client over an ASGI transport), experiences, PEFT-shaped adapter files, and the
backend (SQLite or PostgreSQL) a test of the memory runs on.

Three embedding dimensions are in use: EMBED_DIM (32, the tiny policy's: the default of `memory_app`),
DIM (8: the memory suite's stores, and the replica tests') and SMALL_DIM (4: the SDK and client
failover tests' store, which pass `embedding_dim=SMALL_DIM`)."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from expres.clients.sdk import AsyncMemoryClient
from expres.services.memory.config import MemorySettings
from expres.services.memory.main import create_app as create_memory_app
from tests.support.policy import EMBED_DIM

DIM = 8
SMALL_DIM = 4
ENCODER = "test-encoder"


def memory_settings(data_dir: Path, embedding_dim: int = EMBED_DIM, **overrides: Any) -> MemorySettings:
    return MemorySettings(data_dir=data_dir, embedding_dim=embedding_dim, **overrides)


def memory_app(data_dir: Path, embedding_dim: int = EMBED_DIM, **settings: Any) -> Any:
    return create_memory_app(memory_settings(data_dir, embedding_dim, **settings))


def select_backend(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str | None:
    """The memory backend of this run of a test parametrized over "sqlite" and "postgresql": None for
    SQLite (EXPRES_DATABASE_URL unset), else a fresh database of the session's PostgreSQL cluster, whose
    URL it sets in EXPRES_DATABASE_URL. A test marked `sqlite_only` is skipped on PostgreSQL."""
    monkeypatch.delenv("EXPRES_DATABASE_URL", raising=False)
    if request.param == "sqlite":
        return None
    if request.node.get_closest_marker("sqlite_only"):
        pytest.skip("about the SQLite file itself")
    url: str = request.getfixturevalue("new_postgres_database")()
    monkeypatch.setenv("EXPRES_DATABASE_URL", url)
    return url


def asgi_memory_client(memory_app: Any) -> AsyncMemoryClient:
    """An async SDK client that calls `memory_app` in-process (its lifespan must already run)."""
    http = httpx.AsyncClient(transport=httpx.ASGITransport(app=memory_app), base_url="http://memory")
    return AsyncMemoryClient(http_client=http)


def basis(index: int, dim: int = DIM) -> list[float]:
    vector = [0.0] * dim
    vector[index] = 1.0
    return vector


def experience_payload(embedding: list[float], **overrides: Any) -> dict[str, Any]:
    """One experience as the HTTP API takes it (the memory suite's: a 4-step chunk and a state)."""
    payload: dict[str, Any] = {
        "embedding": embedding,
        "encoder_id": ENCODER,
        "instruction": "put the mug on the plate",
        "instruction_tokens": [5, 17, 3],
        "task": "mug",
        "domain": "target",
        "episode_id": "ep-0",
        "step_index": 0,
        "action_chunk": [[0.1, 0.0, -0.1, 0.0, 0.0, 0.2, 1.0]] * 4,
        "state": [0.0] * 9,
        "success": True,
        "source": "policy",
    }
    payload.update(overrides)
    return payload


def experience(
    embedding: list[float] | np.ndarray,
    *,
    success: bool = True,
    episode: str = "ep-1",
    step: int = 0,
    task: str = "mug",
) -> dict[str, Any]:
    """One experience as the SDK clients take it (numpy arrays allowed, a 2-step chunk, no state)."""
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


def safetensors_bytes() -> bytes:
    header = json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}).encode()
    return struct.pack("<Q", len(header)) + header + struct.pack("<2f", 1.0, 2.0)


def peft_files() -> dict[str, bytes]:
    """A valid PEFT adapter's files by name, as the registry and the HTTP upload take them."""
    config = {"peft_type": "LORA", "r": 32, "target_modules": ["q_proj", "v_proj"]}
    return {
        "adapter_config.json": json.dumps(config).encode(),
        "adapter_model.safetensors": safetensors_bytes(),
    }


def write_adapter(directory: Path, weights: bytes = b"\x00" * 16) -> Path:
    """A PEFT-shaped adapter directory: a JSON config and a minimal valid safetensors file."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "adapter_config.json").write_text(json.dumps({"r": 32, "target_modules": ["q", "v"]}))
    header = json.dumps({"__metadata__": {"format": "pt"}}).encode()
    (directory / "adapter_model.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + weights)
    return directory
