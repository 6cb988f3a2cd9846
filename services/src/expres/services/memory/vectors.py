"""Validation, unit normalisation and byte encoding of embeddings, action chunks, tokens and states."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from expres.schemas.memory import ACTION_DIM
from expres.services.common.exceptions import InvalidInputError

# Below this norm a vector has no direction worth comparing (and normalising it would amplify noise).
MIN_NORM = 1e-12


def unit_embeddings(rows: Sequence[Sequence[float]], dim: int, field: str) -> np.ndarray:
    """Validates `rows` as embeddings of length `dim` and returns them unit-normalised (float32, n x dim).

    Errors name the offending row, e.g. `items.3.embedding: expected 1024 values, got 512`.
    """
    for index, row in enumerate(rows):
        if len(row) != dim:
            raise InvalidInputError(field.format(index=index), f"expected {dim} values, got {len(row)}")
    matrix = np.asarray(rows, dtype=np.float64).reshape(len(rows), dim)
    finite = np.asarray(np.isfinite(matrix).all(axis=1))
    norms = np.linalg.norm(np.where(np.isfinite(matrix), matrix, 0.0), axis=1)
    for index in range(len(rows)):
        if not finite[index]:
            raise InvalidInputError(field.format(index=index), "contains NaN or infinite values")
        if norms[index] < MIN_NORM or not np.isfinite(norms[index]):
            raise InvalidInputError(
                field.format(index=index), "is a zero vector; it has no direction to compare"
            )
    return (matrix / norms[:, None]).astype(np.float32)


def encode_embedding(vector: np.ndarray, dtype: str) -> bytes:
    return np.ascontiguousarray(vector, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()


def decode_embedding(blob: bytes, dim: int) -> np.ndarray:
    """Float32 vector from a stored blob; the blob's length says whether it was stored as float16."""
    if len(blob) == dim * 2:
        # Rounding to float16 moves the vector off the unit sphere by ~1e-4; put it back.
        vector = np.frombuffer(blob, dtype="<f2").astype(np.float32)
        return vector / np.linalg.norm(vector)
    return np.frombuffer(blob, dtype="<f4").astype(np.float32)


def decode_embeddings(blobs: Sequence[bytes], dim: int) -> np.ndarray:
    """n x dim float32 matrix from stored blobs (all of one storage dtype, or mixed)."""
    matrix = np.empty((len(blobs), dim), dtype=np.float32)
    for index, blob in enumerate(blobs):
        matrix[index] = decode_embedding(blob, dim)
    return matrix


def encode_floats(values: Sequence[float] | Sequence[Sequence[float]] | None) -> bytes | None:
    if values is None:
        return None
    return np.asarray(values, dtype="<f4").tobytes()


def decode_actions(blob: bytes) -> list[list[float]]:
    return np.frombuffer(blob, dtype="<f4").reshape(-1, ACTION_DIM).astype(float).tolist()


def decode_floats(blob: bytes | None) -> list[float] | None:
    return None if blob is None else np.frombuffer(blob, dtype="<f4").astype(float).tolist()


def encode_tokens(tokens: Sequence[int]) -> bytes:
    return np.asarray(tokens, dtype="<i4").tobytes()


def decode_tokens(blob: bytes) -> list[int]:
    return np.frombuffer(blob, dtype="<i4").astype(int).tolist()
