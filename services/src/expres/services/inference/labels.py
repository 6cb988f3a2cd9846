"""Action-chunk labels from an executed trajectory (paper 4.1: each experience is labelled with the
actions that followed its observation)."""

from __future__ import annotations

import numpy as np


def chunk_label(actions: np.ndarray, step_index: int, chunk_size: int) -> np.ndarray:
    """Actions `step_index .. step_index + H - 1` of the (T, 7) trajectory, the last action repeated
    past its end (the robot holds its final command), as float32 (H, 7)."""
    total = actions.shape[0]
    if not 0 <= step_index < total:
        raise ValueError(f"step_index {step_index} outside the trajectory of {total} actions")
    indices = np.minimum(np.arange(step_index, step_index + chunk_size), total - 1)
    return np.asarray(actions[indices], dtype=np.float32)
