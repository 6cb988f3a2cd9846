"""The fused vision encoder f: RGB -> e = [semantic ; spatial] in R^1024, unit norm.

It mirrors the paper's SigLIP + DINOv2 fusion with a small convolutional trunk that runs on a CPU:
- semantic half (768): the last feature map pooled on a 2x2 grid and projected, then layer-normalised
  so its norm is a constant; it says what the scene looks like,
- spatial half (256): 128 spatial-softmax keypoints (expected x, y of learned feature maps) read from a
  finer stage; they say where things are, which is what manipulation needs.
The concatenation is L2-normalised right after extraction (paper 4.1). GroupNorm rather than BatchNorm
keeps it batch-independent and deterministic, and normalises away global brightness per image.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from expres.services.policy.config import EncoderConfig

# Relative weight of the keypoint half: with it the spatial half carries about a third of the norm, so
# object positions matter in cosine similarity (retrieval) as much as appearance does.
_SPATIAL_WEIGHT = 0.7


class ConvStage(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, stride: int, kernel: int = 3) -> None:
        super().__init__()
        self.down = nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2)
        self.norm1 = nn.GroupNorm(_groups(out_channels), out_channels)
        self.conv = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.norm2 = nn.GroupNorm(_groups(out_channels), out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.gelu(self.norm1(self.down(x)))
        return F.gelu(x + self.norm2(self.conv(x)))  # residual: deeper stages train faster


class SpatialSoftmax(nn.Module):
    """Feature maps -> expected (x, y) of each map's softmax, in [-1, 1] image coordinates."""

    def __init__(self, in_channels: int, n_keypoints: int) -> None:
        super().__init__()
        self.to_maps = nn.Conv2d(in_channels, n_keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        maps = self.to_maps(features)
        b, k, h, w = maps.shape
        attention = torch.softmax(maps.flatten(2) * torch.exp(-self.log_temperature), dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        expected_x = attention @ grid_x.reshape(-1, 1)
        expected_y = attention @ grid_y.reshape(-1, 1)
        return torch.cat([expected_x, expected_y], dim=-1).reshape(b, 2 * k)


class FusedVisionEncoder(nn.Module):
    """uint8-derived float images (B, 3, S, S) in [0, 1] -> (B, 1024) unit-norm embeddings."""

    # Fixed per-channel normalisation of the input (part of the preprocessing the encoder id covers).
    PIXEL_MEAN = (0.5, 0.5, 0.5)
    PIXEL_STD = (0.25, 0.25, 0.25)
    pixel_mean: torch.Tensor
    pixel_std: torch.Tensor

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        channels = config.channels
        stages = [ConvStage(3, channels[0], stride=2, kernel=5)]
        stages += [ConvStage(channels[i - 1], channels[i], stride=2) for i in range(1, len(channels))]
        self.stages = nn.ModuleList(stages)
        self.keypoints = SpatialSoftmax(channels[config.keypoint_stage], config.n_keypoints)
        self.semantic = nn.Linear(channels[-1] * 4, config.semantic_dim)
        self.register_buffer("pixel_mean", torch.tensor(self.PIXEL_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(self.PIXEL_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = (images - self.pixel_mean) / self.pixel_std
        keypoint_features = None
        for index, stage in enumerate(self.stages):
            x = stage(x)
            if index == self.config.keypoint_stage:
                keypoint_features = x
        assert keypoint_features is not None
        pooled = F.adaptive_avg_pool2d(x, 2).flatten(1)
        semantic = F.layer_norm(self.semantic(pooled), (self.config.semantic_dim,))
        semantic = semantic / math.sqrt(self.config.semantic_dim)  # norm exactly 1
        spatial = self.keypoints(keypoint_features) * (_SPATIAL_WEIGHT / math.sqrt(self.config.n_keypoints))
        return F.normalize(torch.cat([semantic, spatial], dim=-1), dim=-1)


def resize_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> uint8 (B, 3, size, size), antialiased bilinear resize.

    Pre-training stores its frames through this function and `embed` runs every deployment frame
    through it, so the encoder sees the same pixels from a 224x224 camera in both.
    """
    if images.dim() != 4 or images.shape[-1] != 3 or images.dtype != torch.uint8:
        raise ValueError(
            f"images must be uint8 with shape (B, H, W, 3), got {images.dtype} {tuple(images.shape)}"
        )
    x = images.permute(0, 3, 1, 2)
    if x.shape[-2:] == (size, size):
        return x.contiguous()
    x = F.interpolate(x.float(), size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    # interpolate keeps the channels-last layout of a stacked (B, H, W, 3) batch. NCHW makes a frame's
    # embedding independent of how its batch was laid out (the layouts agree only to ~1e-7), and the
    # encoder's convolutions run faster on it here.
    return x.round_().clamp_(0, 255).to(torch.uint8).contiguous()


def to_unit_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, 3, S, S) -> float (B, 3, S, S) in [0, 1]."""
    return images.float().div_(255.0)


def _groups(channels: int) -> int:
    for groups in (8, 4, 2):
        if channels % groups == 0:
            return groups
    return 1
