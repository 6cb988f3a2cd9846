"""What the inference, trainer and integration tests share: a tiny policy checkpoint (32-d embeddings,
chunks of 4), the real memory app over an ASGI transport, adapters, and encoded frames."""

from __future__ import annotations

import base64
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import torch

from expres.clients.sdk import AsyncMemoryClient
from expres.services.inference.images import encode_png
from expres.services.memory.config import MemorySettings
from expres.services.memory.main import create_app as create_memory_app
from expres.services.policy.action_tokenizer import ActionTokenizer
from expres.services.policy.adaptation import write_random_adapter
from expres.services.policy.checkpoint import save_checkpoint
from expres.services.policy.config import ActionConfig, EncoderConfig, PolicyConfig, TrunkConfig
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.model import ActionSpace, VLAModel
from expres.services.policy.normalization import ActionNormalizer, StateNormalizer

STATE_DIM = 5
CHUNK = 4
TINY = PolicyConfig(
    encoder=EncoderConfig(image_size=32, channels=(8, 16), semantic_dim=24, spatial_dim=8, keypoint_stage=0),
    trunk=TrunkConfig(
        d_model=32, n_layers=2, n_heads=2, mlp_ratio=2, embedding_tokens=2, hidden_dim=16, state_dim=STATE_DIM
    ),
    action=ActionConfig(chunk_size=CHUNK, action_dim=7, n_bins=32),
)
EMBED_DIM = TINY.encoder.embed_dim
INSTRUCTION = "put the cube in the bowl"


def make_tiny_checkpoint(directory: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.05, 0.05, size=(500, 7)).astype(np.float32)
    actions[:, 6] = np.where(rng.random(500) > 0.5, 1.0, -1.0)
    states = rng.normal(size=(200, STATE_DIM)).astype(np.float32)
    space = ActionSpace(
        ActionNormalizer.fit(actions, 6), ActionTokenizer(TINY.action.n_bins), StateNormalizer.fit(states)
    )
    torch.manual_seed(seed)
    save_checkpoint(directory, VLAModel(TINY), space, {"data": "synthetic test", "seed": seed})
    return directory


def memory_settings(data_dir: Path, **overrides: Any) -> MemorySettings:
    return MemorySettings(data_dir=data_dir, embedding_dim=EMBED_DIM, **overrides)


def asgi_memory_client(memory_app: Any) -> AsyncMemoryClient:
    """An async SDK client that calls `memory_app` in-process (its lifespan must already run)."""
    http = httpx.AsyncClient(transport=httpx.ASGITransport(app=memory_app), base_url="http://memory")
    return AsyncMemoryClient(http_client=http)


def memory_app(data_dir: Path, **overrides: Any) -> Any:
    return create_memory_app(memory_settings(data_dir, **overrides))


def random_frame(seed: int, size: int = 48) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(size, size, 3), dtype=np.uint8)


def png_b64(pixels: np.ndarray) -> str:
    return base64.b64encode(encode_png(pixels)).decode()


def raw_image(pixels: np.ndarray) -> dict[str, Any]:
    return {"format": "raw", "data": base64.b64encode(pixels.tobytes()).decode(), "shape": list(pixels.shape)}


def actions(count: int, seed: int = 0) -> list[list[float]]:
    rows = np.random.default_rng(seed).uniform(-0.05, 0.05, size=(count, 7))
    rows[:, 6] = 1.0
    return rows.round(5).tolist()


def write_lora_adapter(policy: EmbeddedPolicy, directory: Path, seed: int = 0, scale: float = 3.0) -> Path:
    """A PEFT adapter for `policy` whose LoRA weights are random and large, so it visibly changes the
    chunks (a freshly trained one starts at B = 0, i.e. the base model)."""
    return write_random_adapter(policy, directory, seed, ["q_proj", "v_proj"], scale)


def adapter_metadata(
    policy: EmbeddedPolicy, gate_passed: bool | None = True, activate: bool = True
) -> dict[str, Any]:
    metrics: dict[str, Any] = {"activate": activate}
    if gate_passed is not None:
        metrics["gate"] = {"passed": gate_passed}
    return {
        "base_checkpoint_id": policy.checkpoint_id,
        "encoder_id": policy.encoder_id,
        "method": "full",
        "metrics": metrics,
    }
