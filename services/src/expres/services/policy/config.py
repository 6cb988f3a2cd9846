"""Architecture of the embedded policy, as stored in a checkpoint's config.json.

Plain dataclasses, validated when read back so a hand-edited or foreign config fails with a message that
names the field, not with a shape error deep inside torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


class ConfigError(ValueError):
    """A checkpoint or adapter configuration that does not describe a usable model."""


@dataclass(frozen=True)
class EncoderConfig:
    """The fused vision encoder f: RGB -> [semantic ; spatial], L2-normalised."""

    # Internal input size; any input image is resized to this square first. Small because training the
    # encoder end to end on two shared CPU cores is the bottleneck of pre-training (objects stay >= 4 px).
    image_size: int = 80
    channels: tuple[int, ...] = (16, 32, 64, 128)  # one stage per entry, each halving the resolution
    semantic_dim: int = 768  # globally pooled appearance features (the paper's SigLIP half)
    spatial_dim: int = 256  # spatial-softmax keypoints, 2 coordinates each (the paper's DINOv2 half)
    keypoint_stage: int = 1  # stage whose feature map the keypoints are read from (finer = more precise)

    @property
    def embed_dim(self) -> int:
        return self.semantic_dim + self.spatial_dim

    @property
    def n_keypoints(self) -> int:
        return self.spatial_dim // 2

    def validate(self) -> None:
        _positive(self, "image_size", "semantic_dim", "spatial_dim")
        if self.image_size % 8:
            raise ConfigError(f"encoder.image_size must be a multiple of 8, got {self.image_size}")
        if self.spatial_dim % 2:
            raise ConfigError(f"encoder.spatial_dim must be even (x, y per keypoint), got {self.spatial_dim}")
        if len(self.channels) < 2 or any(c <= 0 for c in self.channels):
            raise ConfigError(f"encoder.channels must list >= 2 positive widths, got {list(self.channels)}")
        if not 0 <= self.keypoint_stage < len(self.channels):
            raise ConfigError(
                f"encoder.keypoint_stage must index encoder.channels (0..{len(self.channels) - 1}), "
                f"got {self.keypoint_stage}"
            )


@dataclass(frozen=True)
class TrunkConfig:
    """The trunk g_phi: a transformer over embedding, instruction and state tokens plus H action queries."""

    d_model: int = 128
    n_layers: int = 3
    n_heads: int = 4
    mlp_ratio: int = 4
    embedding_tokens: int = 4  # the 1024-d embedding enters as this many tokens
    hidden_dim: int = 512  # the penultimate representation h that THCL uses
    instruction_dim: int = 384  # all-MiniLM-L6-v2 sentence embedding
    state_dim: int = 0  # proprio state size; 0 = the model takes no state
    dropout: float = 0.0

    def validate(self) -> None:
        _positive(self, "d_model", "n_layers", "n_heads", "mlp_ratio", "embedding_tokens", "hidden_dim")
        _positive(self, "instruction_dim")
        if self.d_model % self.n_heads:
            raise ConfigError(
                f"trunk.d_model ({self.d_model}) must be divisible by trunk.n_heads ({self.n_heads})"
            )
        if self.state_dim < 0:
            raise ConfigError(f"trunk.state_dim must be >= 0, got {self.state_dim}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"trunk.dropout must be in [0, 1), got {self.dropout}")


@dataclass(frozen=True)
class ActionConfig:
    """Action chunk of H steps, each 7-D, every dimension discretised into uniform bins over [-1, 1]."""

    chunk_size: int = 8
    action_dim: int = 7
    n_bins: int = 256
    gripper_index: int = 6  # this dimension is binary (open / closed) rather than percentile-scaled

    def validate(self) -> None:
        _positive(self, "chunk_size", "action_dim")
        if self.n_bins < 2:
            raise ConfigError(f"action.n_bins must be >= 2, got {self.n_bins}")
        if not -1 <= self.gripper_index < self.action_dim:
            raise ConfigError(
                f"action.gripper_index must be -1 (none) or < action.action_dim, got {self.gripper_index}"
            )


@dataclass(frozen=True)
class PolicyConfig:
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)
    trunk: TrunkConfig = dataclasses.field(default_factory=TrunkConfig)
    action: ActionConfig = dataclasses.field(default_factory=ActionConfig)

    def validate(self) -> PolicyConfig:
        self.encoder.validate()
        self.trunk.validate()
        self.action.validate()
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        if not isinstance(data, Mapping):
            raise ConfigError(f"architecture must be an object, got {type(data).__name__}")
        _reject_unknown("architecture", data, {"encoder", "trunk", "action"})
        parts = {
            "encoder": _section(EncoderConfig, "encoder", data.get("encoder", {})),
            "trunk": _section(TrunkConfig, "trunk", data.get("trunk", {})),
            "action": _section(ActionConfig, "action", data.get("action", {})),
        }
        return cls(**parts).validate()


def _section(kind: type, name: str, data: Any) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"architecture.{name} must be an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(kind)}
    _reject_unknown(f"architecture.{name}", data, set(fields))
    values: dict[str, Any] = {}
    for key, value in data.items():
        default = getattr(kind(), key)
        values[key] = _coerce(f"architecture.{name}.{key}", value, default)
    return kind(**values)


def _coerce(path: str, value: Any, default: Any) -> Any:
    """Accept JSON's spelling of each field's type (lists for tuples, ints for floats), nothing looser."""
    if isinstance(default, bool) or isinstance(value, bool):
        raise ConfigError(f"{path}: booleans are not accepted here, got {value!r}")
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple) or not all(isinstance(v, int) for v in value):
            raise ConfigError(f"{path} must be a list of integers, got {value!r}")
        return tuple(value)
    if isinstance(default, int):
        if not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if not isinstance(value, int | float):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        return float(value)
    raise ConfigError(f"{path}: unsupported field type {type(default).__name__}")


def _reject_unknown(path: str, data: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{path} has unknown field(s) {unknown}; expected some of {sorted(allowed)}")


def _positive(section: Any, *names: str) -> None:
    for name in names:
        value = getattr(section, name)
        if value <= 0:
            raise ConfigError(f"{type(section).__name__}.{name} must be > 0, got {value}")
