"""Procedural cloth and surface textures, generated deterministically so that no image files ship."""

from __future__ import annotations

import numpy as np

from expres.clients.sim.domains import Surface

TEXTURE_PIXELS = 256


def texture_rgb(surface: Surface) -> np.ndarray | None:
    """(H, W, 3) uint8 pattern for a textured surface, None for a plain one."""
    if surface.texture == "plain":
        return None
    base = np.asarray(surface.colour, dtype=np.float64)
    accent = np.asarray(surface.texture_colour, dtype=np.float64)
    n = TEXTURE_PIXELS
    v, u = np.mgrid[0:n, 0:n] / n
    if surface.texture == "checker":
        weight = ((np.floor(u * 8) + np.floor(v * 8)) % 2).astype(np.float64)
    elif surface.texture == "plaid":
        # Two interleaved stripe families per axis, as woven tartan cloth has.
        wide = (np.abs(((u * 4) % 1) - 0.5) < 0.12).astype(np.float64)
        wide_v = (np.abs(((v * 4) % 1) - 0.5) < 0.12).astype(np.float64)
        thin = (np.abs(((u * 4 + 0.25) % 1) - 0.5) < 0.03) | (np.abs(((v * 4 + 0.25) % 1) - 0.5) < 0.03)
        weight = np.clip(0.45 * wide + 0.45 * wide_v + 0.8 * thin, 0.0, 1.0)
    elif surface.texture == "grain":
        rng = np.random.default_rng(7)
        phase = rng.uniform(0, 2 * np.pi, size=3)
        rings = np.sin(2 * np.pi * (v * 14 + 0.3 * np.sin(2 * np.pi * u * 1.5 + phase[0])) + phase[1])
        weight = 0.5 + 0.5 * rings * (0.6 + 0.4 * np.sin(2 * np.pi * u * 3 + phase[2]))
    else:  # noise: a fine speckle, like felt
        weight = np.random.default_rng(11).uniform(0.0, 1.0, size=(n, n))
    rgb = base[None, None, :] * (1 - weight[..., None]) + accent[None, None, :] * weight[..., None]
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
