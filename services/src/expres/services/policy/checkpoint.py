"""Checkpoint directories: config.json (architecture, statistics, ids, provenance) + model.safetensors.

Weights are stored in fp16 (the shipped checkpoint must stay <= 25 MB) and loaded into fp32. The
encoder id is a hash of the encoder's stored weights and its preprocessing: it names the embedding space,
and loading re-derives it so a checkpoint whose weights were swapped or damaged is refused.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from expres.schemas.defaults import EXECUTE_STEPS
from expres.services.policy.action_tokenizer import ActionTokenizer
from expres.services.policy.config import ConfigError, PolicyConfig
from expres.services.policy.encoder import FusedVisionEncoder
from expres.services.policy.model import ActionSpace, VLAModel
from expres.services.policy.normalization import ActionNormalizer, StateNormalizer

FORMAT = "expres-vla-checkpoint"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


class CheckpointError(ValueError):
    """A checkpoint directory that cannot be loaded, with the reason."""


def default_checkpoint_dir() -> Path:
    """The checkpoint shipped in the repository."""
    return Path(__file__).resolve().parent / "checkpoints" / "default"


def shipped_adaptation_defaults() -> dict[str, Any]:
    """The adaptation hyper-parameters tuned for the shipped checkpoint: the starting point a newly
    pre-trained checkpoint of the same architecture family carries until it is tuned itself."""
    defaults = read_checkpoint_config(default_checkpoint_dir()).get("adaptation_defaults") or {}
    return dict(defaults) if isinstance(defaults, dict) else {}


@dataclass
class Checkpoint:
    model: VLAModel
    action_space: ActionSpace
    encoder_id: str
    checkpoint_id: str
    execute_steps: int = EXECUTE_STEPS
    state_layout: list[str] | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    # Adaptation hyper-parameters tuned for this model (the trainer's `default` preset); {}: the paper's.
    adaptation_defaults: dict[str, Any] = field(default_factory=dict)

    @property
    def config(self) -> PolicyConfig:
        return self.model.config


def encoder_id_of(encoder: FusedVisionEncoder) -> str:
    digest = hashlib.sha256()
    preprocessing = {
        "architecture": encoder.config.__dict__,
        "resize": "bilinear-antialias-uint8",
        "pixel_mean": FusedVisionEncoder.PIXEL_MEAN,
        "pixel_std": FusedVisionEncoder.PIXEL_STD,
    }
    digest.update(json.dumps(preprocessing, sort_keys=True, default=list).encode())
    _hash_tensors(digest, encoder.state_dict())
    return "fused-cnn-" + digest.hexdigest()[:16]


def checkpoint_id_of(model: VLAModel, statistics: Mapping[str, Any]) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps({"arch": model.config.to_dict(), "stats": statistics}, sort_keys=True).encode())
    _hash_tensors(digest, model.state_dict())
    return "expres-vla-" + digest.hexdigest()[:16]


def _hash_tensors(digest: Any, tensors: Mapping[str, torch.Tensor]) -> None:
    # Hash the fp16 form: the ids of a model before saving and after loading it must agree.
    for name in sorted(tensors):
        digest.update(name.encode())
        digest.update(tensors[name].detach().to(torch.float16).contiguous().cpu().numpy().tobytes())


def round_to_storage_precision(model: torch.nn.Module) -> None:
    """Round weights to fp16 in place, so a freshly trained model behaves as its saved checkpoint will."""
    with torch.no_grad():
        for tensor in model.state_dict().values():
            if tensor.is_floating_point():
                tensor.copy_(tensor.to(torch.float16).to(tensor.dtype))


def save_checkpoint(
    directory: Path,
    model: VLAModel,
    action_space: ActionSpace,
    provenance: Mapping[str, Any],
    execute_steps: int = EXECUTE_STEPS,
    state_layout: list[str] | None = None,
    adaptation_defaults: Mapping[str, Any] | None = None,
) -> Checkpoint:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    round_to_storage_precision(model)
    statistics = _statistics(action_space)
    encoder_id = encoder_id_of(model.encoder)
    checkpoint_id = checkpoint_id_of(model, statistics)
    tensors = {
        name: t.detach().to(torch.float16).contiguous().cpu() for name, t in model.state_dict().items()
    }
    save_file(tensors, str(directory / WEIGHTS_FILE), metadata={"format": FORMAT})
    config = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "checkpoint_id": checkpoint_id,
        "encoder_id": encoder_id,
        "architecture": model.config.to_dict(),
        **statistics,
        "execute_steps": execute_steps,
        "state_layout": state_layout,
        "provenance": dict(provenance),
        "adaptation_defaults": dict(adaptation_defaults or {}),
    }
    (directory / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
    return Checkpoint(
        model,
        action_space,
        encoder_id,
        checkpoint_id,
        execute_steps,
        state_layout,
        dict(provenance),
        dict(adaptation_defaults or {}),
    )


def load_checkpoint(directory: Path | None = None, device: str = "cpu") -> Checkpoint:
    directory = Path(directory) if directory is not None else default_checkpoint_dir()
    config = read_checkpoint_config(directory)
    architecture = _parse(lambda: PolicyConfig.from_dict(config["architecture"]), directory)
    action_space = _parse(lambda: _action_space(config, architecture), directory)
    model = VLAModel(architecture)
    try:
        tensors = load_file(str(directory / WEIGHTS_FILE))
    except (FileNotFoundError, SafetensorError, OSError) as exc:
        raise CheckpointError(f"{directory / WEIGHTS_FILE}: cannot read weights ({exc})") from exc
    _check_tensors(directory, model, tensors)
    model.load_state_dict({name: t.float() for name, t in tensors.items()})
    model.eval().requires_grad_(False)
    encoder_id = encoder_id_of(model.encoder)
    if encoder_id != config["encoder_id"]:
        raise CheckpointError(
            f"{directory}: encoder weights hash to {encoder_id} but config.json says {config['encoder_id']}; "
            "the weights were replaced or damaged"
        )
    execute_steps = config.get("execute_steps", EXECUTE_STEPS)
    if not isinstance(execute_steps, int) or not 1 <= execute_steps <= architecture.action.chunk_size:
        raise CheckpointError(
            f"{directory}: execute_steps must be an integer in [1, {architecture.action.chunk_size}], "
            f"got {execute_steps!r}"
        )
    adaptation_defaults = config.get("adaptation_defaults") or {}
    if not isinstance(adaptation_defaults, dict):
        raise CheckpointError(
            f"{directory}: adaptation_defaults must be an object of setting -> value, "
            f"got {type(adaptation_defaults).__name__}"
        )
    return Checkpoint(
        model.to(device),
        action_space,
        encoder_id,
        str(config["checkpoint_id"]),
        execute_steps,
        config.get("state_layout"),
        dict(config.get("provenance") or {}),
        dict(adaptation_defaults),
    )


def read_checkpoint_config(directory: Path) -> dict[str, Any]:
    path = Path(directory) / CONFIG_FILE
    if not Path(directory).is_dir():
        raise CheckpointError(f"checkpoint directory {directory} does not exist")
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{path} is missing: a checkpoint is config.json + {WEIGHTS_FILE}") from exc
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise CheckpointError(f"{path}: field 'format' must be {FORMAT!r}")
    if config.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: field 'format_version' is {config.get('format_version')!r}, this code reads {FORMAT_VERSION}"
        )
    for key in ("checkpoint_id", "encoder_id", "architecture", "action_stats"):
        if key not in config:
            raise CheckpointError(f"{path}: required field {key!r} is missing")
    return config


def _statistics(action_space: ActionSpace) -> dict[str, Any]:
    state = action_space.state_normalizer
    return {
        "action_stats": action_space.normalizer.to_dict(),
        "state_stats": state.to_dict() if state is not None else None,
    }


def _action_space(config: Mapping[str, Any], architecture: PolicyConfig) -> ActionSpace:
    action = architecture.action
    normalizer = ActionNormalizer.from_dict(config["action_stats"], action.action_dim)
    if normalizer.gripper_index != action.gripper_index:
        raise ConfigError(
            f"action_stats.gripper_index ({normalizer.gripper_index}) differs from "
            f"architecture.action.gripper_index ({action.gripper_index})"
        )
    state_dim = architecture.trunk.state_dim
    state_stats = config.get("state_stats")
    if state_dim and state_stats is None:
        raise ConfigError(f"state_stats is required: architecture.trunk.state_dim is {state_dim}")
    state = (
        StateNormalizer.from_dict(state_stats, state_dim) if state_dim and state_stats is not None else None
    )
    return ActionSpace(normalizer, ActionTokenizer(action.n_bins), state)


def _check_tensors(directory: Path, model: VLAModel, tensors: Mapping[str, torch.Tensor]) -> None:
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{directory / WEIGHTS_FILE} does not match config.json's architecture: "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
        )
    for name, tensor in tensors.items():
        if tuple(tensor.shape) != tuple(expected[name].shape):
            raise CheckpointError(
                f"{directory / WEIGHTS_FILE}: tensor {name} has shape {tuple(tensor.shape)}, "
                f"architecture expects {tuple(expected[name].shape)}"
            )
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(f"{directory / WEIGHTS_FILE}: tensor {name} holds NaN or infinite values")


def _parse(build: Any, directory: Path) -> Any:
    try:
        return build()
    except ConfigError as exc:
        raise CheckpointError(f"{directory / CONFIG_FILE}: {exc}") from exc
