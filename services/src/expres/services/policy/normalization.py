"""Action and state normalisation with statistics that travel inside the checkpoint.

Actions follow OpenVLA's recipe: each continuous dimension maps its 1st..99th percentile range onto
[-1, 1] (clipped beyond), the gripper is binary (-1 open side, +1 closed side). States are standardised.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from expres.services.policy.config import ConfigError

_MIN_RANGE = 1e-6  # a dimension that never varied in the data still de-normalises to its constant


@dataclass(frozen=True)
class ActionNormalizer:
    low: np.ndarray  # (D,) 1st percentile per dimension
    high: np.ndarray  # (D,) 99th percentile per dimension
    gripper_index: int  # -1 when no dimension is binary
    gripper_open: float  # raw value of the gripper dimension for "open" (maps to -1)
    gripper_closed: float  # raw value for "closed" (maps to +1)

    @classmethod
    def fit(cls, actions: np.ndarray, gripper_index: int) -> ActionNormalizer:
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, np.shape(actions)[-1])
        if actions.shape[0] == 0:
            raise ValueError("cannot fit action statistics on zero actions")
        low = np.percentile(actions, 1, axis=0)
        high = np.percentile(actions, 99, axis=0)
        gripper_open = gripper_closed = 0.0
        if gripper_index >= 0:
            column = actions[:, gripper_index]
            gripper_open, gripper_closed = float(column.min()), float(column.max())
        return cls(
            low.astype(np.float32), high.astype(np.float32), gripper_index, gripper_open, gripper_closed
        )

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    def normalize(self, actions: np.ndarray) -> np.ndarray:
        """Raw (..., D) -> (..., D) in [-1, 1]."""
        actions = np.asarray(actions, dtype=np.float32)
        self._check_dim(actions)
        span = np.maximum(self.high - self.low, _MIN_RANGE)
        out = np.clip(2.0 * (actions - self.low) / span - 1.0, -1.0, 1.0)
        if self.gripper_index >= 0:
            midpoint = 0.5 * (self.gripper_open + self.gripper_closed)
            closed = actions[..., self.gripper_index] > midpoint
            out[..., self.gripper_index] = np.where(closed, 1.0, -1.0)
        return out.astype(np.float32)

    def denormalize(self, normalized: np.ndarray) -> np.ndarray:
        """(..., D) in [-1, 1] -> raw (..., D); the gripper snaps to its open or closed value."""
        normalized = np.clip(np.asarray(normalized, dtype=np.float32), -1.0, 1.0)
        self._check_dim(normalized)
        span = np.maximum(self.high - self.low, _MIN_RANGE)
        out = (normalized + 1.0) * 0.5 * span + self.low
        if self.gripper_index >= 0:
            closed = normalized[..., self.gripper_index] > 0.0
            out[..., self.gripper_index] = np.where(closed, self.gripper_closed, self.gripper_open)
        return out.astype(np.float32)

    def _check_dim(self, array: np.ndarray) -> None:
        if array.shape[-1] != self.dim:
            raise ValueError(f"actions must have last dimension {self.dim}, got shape {array.shape}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "gripper_index": self.gripper_index,
            "gripper_open": self.gripper_open,
            "gripper_closed": self.gripper_closed,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], action_dim: int) -> ActionNormalizer:
        low = _vector(data, "action_stats.low", action_dim)
        high = _vector(data, "action_stats.high", action_dim)
        if np.any(high < low):
            raise ConfigError("action_stats.high must be >= action_stats.low in every dimension")
        try:
            return cls(
                low,
                high,
                int(data["gripper_index"]),
                float(data["gripper_open"]),
                float(data["gripper_closed"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(
                f"action_stats needs gripper_index, gripper_open, gripper_closed: {exc}"
            ) from exc


@dataclass(frozen=True)
class StateNormalizer:
    mean: np.ndarray  # (S,)
    std: np.ndarray  # (S,)

    @classmethod
    def fit(cls, states: np.ndarray) -> StateNormalizer:
        states = np.asarray(states, dtype=np.float64).reshape(-1, np.shape(states)[-1])
        return cls(states.mean(0).astype(np.float32), np.maximum(states.std(0), 1e-3).astype(np.float32))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def normalize(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=np.float32)
        if states.shape[-1] != self.dim:
            raise ValueError(f"state must have last dimension {self.dim}, got shape {states.shape}")
        return ((states - self.mean) / self.std).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], state_dim: int) -> StateNormalizer:
        std = _vector(data, "state_stats.std", state_dim)
        if np.any(std <= 0):
            raise ConfigError("state_stats.std must be > 0 in every dimension")
        return cls(_vector(data, "state_stats.mean", state_dim), std)


def _vector(data: Mapping[str, Any], path: str, length: int) -> np.ndarray:
    key = path.rsplit(".", 1)[1]
    value = data.get(key) if isinstance(data, Mapping) else None
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        array = np.zeros(0, dtype=np.float32)
    if value is None or array.shape != (length,) or not np.all(np.isfinite(array)):
        raise ConfigError(f"{path} must be a list of {length} finite numbers, got {value!r}")
    return array
