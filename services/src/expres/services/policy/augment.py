"""Strong photometric and geometric augmentation of training frames for the encoder: in pre-training,
and in an adaptation that lets the encoder learn a site from a dozen demonstrations.

A frozen encoder has to be robust the way SigLIP/DINOv2 are: the deployment domain changes
lighting, colours, textures and the camera pose a little, and the embedding must still locate objects.
Everything runs batched in torch on uint8-derived float images (B, 3, S, S) in [0, 1], with a generator
so that runs are reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentConfig:
    shift: float = 0.04  # max translation, fraction of the image side (relative positions must survive)
    scale: float = 0.04  # max zoom in/out
    rotate_deg: float = 2.0
    brightness: float = 0.4  # multiplicative, 1 +- this
    contrast: float = 0.4
    saturation: float = 0.5
    channel_gain: float = 0.15  # per-channel colour cast
    gamma: float = 0.3
    hue_mix: float = 0.1  # random mixing between channels (a cheap hue rotation)
    noise: float = 0.03  # max std of additive Gaussian pixel noise
    grayscale_p: float = 0.05
    blur_p: float = 0.2


def augment(images: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """(B, 3, S, S) float in [0, 1] -> augmented copy, same shape."""
    x = _geometric(images, config, generator)
    return _photometric(x, config, generator)


def _uniform(shape: tuple[int, ...], low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    return torch.rand(shape, generator=generator) * (high - low) + low


def _geometric(x: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    b = x.shape[0]
    angle = _uniform((b,), -1, 1, generator) * math.radians(config.rotate_deg)
    scale = 1.0 + _uniform((b,), -config.scale, config.scale, generator)
    shift = _uniform((b, 2), -config.shift, config.shift, generator) * 2  # grid units span 2
    cos, sin = torch.cos(angle) / scale, torch.sin(angle) / scale
    theta = torch.stack(
        [torch.stack([cos, -sin, shift[:, 0]], 1), torch.stack([sin, cos, shift[:, 1]], 1)], 1
    )
    grid = F.affine_grid(theta.to(x.dtype), list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def _photometric(x: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    b = x.shape[0]

    def per_image(spread: float) -> torch.Tensor:
        return _uniform((b, 1, 1, 1), 1 - spread, 1 + spread, generator)

    # Channel mixing near identity: shifts hues without a costly HSV round trip.
    mix = torch.eye(3).expand(b, 3, 3) + _uniform((b, 3, 3), -config.hue_mix, config.hue_mix, generator)
    mix = mix / mix.sum(-1, keepdim=True)
    x = torch.einsum("bij,bjhw->bihw", mix, x)
    x = x * _uniform((b, 3, 1, 1), 1 - config.channel_gain, 1 + config.channel_gain, generator)
    x = x * per_image(config.brightness)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * per_image(config.contrast) + mean
    gray = x.mean(dim=1, keepdim=True)
    x = (x - gray) * per_image(config.saturation) + gray
    to_gray = torch.rand((b, 1, 1, 1), generator=generator) < config.grayscale_p
    x = torch.where(to_gray, x.mean(dim=1, keepdim=True).expand_as(x), x)
    x = x.clamp(0, 1) ** per_image(config.gamma)
    blur = torch.rand((b, 1, 1, 1), generator=generator) < config.blur_p
    if bool(blur.any()):
        kernel = torch.tensor([1.0, 2.0, 1.0]) / 4
        kernel2d = (kernel[:, None] * kernel[None, :]).expand(3, 1, 3, 3).to(x.dtype)
        blurred = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), kernel2d, groups=3)
        x = torch.where(blur, blurred, x)
    sigma = _uniform((b, 1, 1, 1), 0, config.noise, generator)
    x = x + torch.randn(x.shape, generator=generator) * sigma
    return x.clamp(0, 1)
