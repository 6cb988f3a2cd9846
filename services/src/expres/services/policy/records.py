"""The experience records adaptation learns from: stored embeddings (paper 4.1), and optionally the
frame each embedding came from, for an adaptation that lets the encoder learn the site."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class TrainingRecord:
    embedding: np.ndarray  # (embed_dim,) float32, unit norm, from the policy's frozen encoder
    instruction: str
    action_chunk: np.ndarray  # (H, action_dim) de-normalised labels from this step onward
    success: bool
    instruction_tokens: tuple[int, ...] = ()
    state: np.ndarray | None = None  # (S,) proprio state, when the robot sent one
    # An expert's step (`source` "demonstration") rather than the robot's own try: `demo_weight` of the
    # adaptation config counts it above a robot-made success, whose luck it does not share.
    demonstration: bool = False
    # The camera frame the embedding was computed from, uint8 (H, W, 3) like a serving image: only an
    # adaptation with `EncoderTraining` reads it (the frozen-encoder recipe never does).
    frame: np.ndarray | None = None

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> TrainingRecord:
        """Build from a JSON-like record (lists for arrays), naming the field that is wrong."""
        if not isinstance(data, Mapping):
            raise ValueError(f"record must be a mapping, got {type(data).__name__}")
        for key in ("embedding", "instruction", "action_chunk", "success"):
            if key not in data:
                raise ValueError(f"record is missing field {key!r}")
        if not isinstance(data["success"], bool | np.bool_):
            raise ValueError(f"record.success must be a boolean, got {data['success']!r}")
        state = data.get("state")
        source = data.get("source", "policy")
        if source not in ("demonstration", "policy"):
            raise ValueError(f"record.source must be 'demonstration' or 'policy', got {source!r}")
        tokens = data.get("instruction_tokens") or ()
        return cls(
            embedding=_array(data["embedding"], "record.embedding", 1),
            instruction=str(data["instruction"]),
            action_chunk=_array(data["action_chunk"], "record.action_chunk", 2),
            success=bool(data["success"]),
            instruction_tokens=tuple(int(t) for t in tokens),
            state=None if state is None else _array(state, "record.state", 1),
            demonstration=source == "demonstration",
        )


@dataclass(frozen=True)
class TrainingBatch:
    """One sample of Algorithm 1: the current experience plus what retrieval found for it."""

    anchor: TrainingRecord
    successes: Sequence[TrainingRecord] = ()  # retrieved from the success buffer (paper: 3)
    failures: Sequence[TrainingRecord] = ()  # retrieved from the failure buffer (paper: 2)
    # Successes of earlier cycles drawn uniformly (experience replay): behaviour cloning only, no THCL.
    replayed: Sequence[TrainingRecord] = ()

    @property
    def records(self) -> list[TrainingRecord]:
        return [self.anchor, *self.successes, *self.failures, *self.replayed]


def check_record(
    record: TrainingRecord, embed_dim: int, chunk_size: int, action_dim: int, where: str
) -> None:
    if record.embedding.shape != (embed_dim,):
        raise ValueError(f"{where}.embedding must have shape ({embed_dim},), got {record.embedding.shape}")
    if record.action_chunk.shape != (chunk_size, action_dim):
        raise ValueError(
            f"{where}.action_chunk must have shape ({chunk_size}, {action_dim}), got {record.action_chunk.shape}"
        )
    if not record.instruction.strip():
        raise ValueError(f"{where}.instruction must be a non-empty string")
    for name, array in (("embedding", record.embedding), ("action_chunk", record.action_chunk)):
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{where}.{name} contains NaN or infinite values")
    frame = record.frame
    if frame is not None and (
        frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3 or min(frame.shape[:2]) < 8
    ):
        raise ValueError(
            f"{where}.frame must be uint8 with shape (H >= 8, W >= 8, 3), got {frame.dtype} {frame.shape}"
        )


def _array(value: Any, path: str, ndim: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path} must be numeric, got {type(value).__name__}") from exc
    if array.ndim != ndim:
        raise ValueError(f"{path} must have {ndim} dimension(s), got shape {array.shape}")
    return array
