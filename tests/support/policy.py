"""A tiny policy checkpoint (32-d embeddings, chunks of 4, a few thousand parameters, random weights,
synthetic statistics), LoRA adapters for it, and encoded frames.

torch and the model are imported by the functions that need them: the constants (EMBED_DIM: the memory
apps' default dimension) import without torch, so the memory and SDK suites do not load it."""

from __future__ import annotations

import base64
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from expres.services.inference.images import encode_png
from expres.services.policy.action_tokenizer import ActionTokenizer
from expres.services.policy.config import ActionConfig, EncoderConfig, PolicyConfig, TrunkConfig
from expres.services.policy.normalization import ActionNormalizer, StateNormalizer

if TYPE_CHECKING:
    from expres.services.policy.embedded import EmbeddedPolicy
    from expres.services.policy.model import ActionSpace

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


def tiny_action_space(seed: int = 0) -> ActionSpace:
    from expres.services.policy.model import ActionSpace

    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.05, 0.05, size=(500, 7)).astype(np.float32)
    actions[:, 6] = np.where(rng.random(500) > 0.5, 1.0, -1.0)
    states = rng.normal(size=(200, STATE_DIM)).astype(np.float32)
    return ActionSpace(
        ActionNormalizer.fit(actions, 6), ActionTokenizer(TINY.action.n_bins), StateNormalizer.fit(states)
    )


def make_tiny_checkpoint(directory: Path, seed: int = 0) -> Path:
    import torch

    from expres.services.policy.checkpoint import save_checkpoint
    from expres.services.policy.model import VLAModel

    space = tiny_action_space(seed)
    torch.manual_seed(seed)
    save_checkpoint(directory, VLAModel(TINY), space, {"data": "synthetic test", "seed": seed})
    return directory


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
    from expres.services.policy.adaptation import write_random_adapter

    return write_random_adapter(policy, directory, seed, ["q_proj", "v_proj"], scale)


def write_encoder_adapter(policy: EmbeddedPolicy, directory: Path, seed: int = 0) -> Path:
    """`write_lora_adapter` plus an encoder of its own (the base one's weights, perturbed), as an
    adaptation that trains the encoder leaves it."""
    import torch
    from safetensors.torch import save_file

    from expres.schemas.jobs import ADAPTER_ENCODER_FILE

    write_lora_adapter(policy, directory, seed)
    generator = torch.Generator().manual_seed(seed)
    encoder = policy.fresh_base_encoder()
    tensors = {
        name: (t + 0.2 * t.abs().mean() * torch.randn(t.shape, generator=generator)).half()
        if t.is_floating_point()
        else t
        for name, t in encoder.state_dict().items()
    }
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(directory / ADAPTER_ENCODER_FILE))
    return directory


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
