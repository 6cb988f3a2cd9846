"""Uniform binning of normalised actions, as OpenVLA's action tokenizer does.

[-1, 1] is cut into `n_bins` equal bins; a value maps to the bin that contains it (the upper edge +1
belongs to the last bin) and a bin decodes to its centre, so the round trip is exact to half a bin.
"""

from __future__ import annotations

import numpy as np


class ActionTokenizer:
    def __init__(self, n_bins: int = 256) -> None:
        if n_bins < 2:
            raise ValueError(f"n_bins must be >= 2, got {n_bins}")
        self.n_bins = n_bins
        self.edges = np.linspace(-1.0, 1.0, n_bins + 1, dtype=np.float64)
        self.centers = ((self.edges[:-1] + self.edges[1:]) / 2).astype(np.float32)

    @property
    def bin_width(self) -> float:
        return 2.0 / self.n_bins

    def encode(self, normalized: np.ndarray) -> np.ndarray:
        """float (...) in [-1, 1] (clipped) -> int64 bin ids (...) in [0, n_bins)."""
        values = np.clip(np.asarray(normalized, dtype=np.float64), -1.0, 1.0)
        ids = np.floor((values + 1.0) / self.bin_width).astype(np.int64)
        return np.clip(ids, 0, self.n_bins - 1)

    def decode(self, ids: np.ndarray) -> np.ndarray:
        """int bin ids (...) -> float32 bin centres (...)."""
        ids = np.asarray(ids)
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_bins):
            raise ValueError(f"bin ids must be in [0, {self.n_bins}), got range [{ids.min()}, {ids.max()}]")
        return self.centers[ids]
