"""A small from-scratch CNN for camera images, and the training-time image augmentation.

Images come in as the dataset and the environments store them: uint8, channel-last (B, H, W, 3).
They are converted and normalised inside, so callers never preprocess.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from arpctl.config import VisionConfig
from arpctl.util.errors import UsageError


def to_float_image(images: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [0, 1]."""
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise UsageError(f"images: expected uint8 (B, H, W, 3), got {images.dtype} {tuple(images.shape)}")
    return images.permute(0, 3, 1, 2).float().div_(255.0)


class ImageAugmentation(nn.Module):
    """Random shift (replicate-pad + random crop, DrQ) and brightness/contrast jitter, per image.

    Active only in training mode; draws from torch's global RNG, so a seed makes it repeatable.
    `shift_pixels` is given for 128-pixel images and scaled to each input's size (cameras of
    different sizes can share one encoder); `pad` is the shift for `image_size`.
    """

    def __init__(self, image_size: tuple[int, int] | None, shift_pixels: int, color_jitter: float):
        super().__init__()
        self.shift_pixels = shift_pixels
        self.pad = self.pad_for(image_size) if image_size else None
        self.color_jitter = color_jitter

    def pad_for(self, size: tuple[int, int]) -> int:
        if self.shift_pixels <= 0:
            return 0
        return max(round(self.shift_pixels * min(size) / 128), 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """float (B, 3, H, W) in [0, 1] -> same shape."""
        if not self.training:
            return x
        pad = self.pad_for(tuple(x.shape[2:]))
        if pad:
            x = self._shift(x, pad)
        if self.color_jitter > 0:
            x = self._jitter(x)
        return x

    @staticmethod
    def _shift(x: torch.Tensor, pad: int) -> torch.Tensor:
        b, _, h, w = x.shape
        padded = F.pad(x, (pad,) * 4, mode="replicate")
        dy = torch.randint(0, 2 * pad + 1, (b, 1, 1), device=x.device)
        dx = torch.randint(0, 2 * pad + 1, (b, 1, 1), device=x.device)
        rows = torch.arange(h, device=x.device)[None, :, None] + dy
        cols = torch.arange(w, device=x.device)[None, None, :] + dx
        batch = torch.arange(b, device=x.device)[:, None, None]
        return padded.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2)

    def _jitter(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        j = self.color_jitter
        brightness = torch.empty(b, 1, 1, 1, device=x.device).uniform_(1 - j, 1 + j)
        contrast = torch.empty(b, 1, 1, 1, device=x.device).uniform_(1 - j, 1 + j)
        x = x * brightness
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        return ((x - mean) * contrast + mean).clamp(0.0, 1.0)


class Float32GroupNorm(nn.GroupNorm):
    """GroupNorm computed in float32 whatever autocast does (as CUDA's autocast already runs it).

    Under CPU bf16 autocast torch computes it in bfloat16, and its backward there is a slow path (about
    a third of the default CNN's training step in a one-off profile). float32 statistics are also the
    more exact ones.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.float())


def group_norm(channels: int) -> nn.GroupNorm:
    groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
    return Float32GroupNorm(groups, channels)


class Mish(nn.Module):
    """nn.Mish computed in float32 whatever autocast does: torch's bf16 mish backward is a slow path
    on the CPU. (A hand-written float32 Mish with its derivative was at most 5% faster still: not kept.)"""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(x.float())


# Mish is the default (VisionConfig.activation says why). A training step of the default CNN under
# bf16 autocast, batch 64 at 64 px, 1 thread: see benchmarks/vision_speed.py for each activation
ACTIVATIONS = {"mish": Mish, "relu": nn.ReLU, "silu": nn.SiLU}


class ConvStage(nn.Module):
    """Stride-2 conv, then a residual 3x3 conv at the new resolution (GroupNorm + activation each)."""

    def __init__(self, in_ch: int, out_ch: int, activation: str = "mish"):
        super().__init__()
        act = ACTIVATIONS[activation]
        self.down = nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, stride=2, padding=1), group_norm(out_ch), act())
        self.res = nn.Sequential(nn.Conv2d(out_ch, out_ch, 3, padding=1), group_norm(out_ch), act())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)
        return x + self.res(x)


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) -> (B, 2C): the expected (x, y) in [-1, 1] of each channel's softmax over pixels.

    Keypoints keep where things are (a goal dot, the gripper), which global pooling throws away.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        attn = torch.softmax(x.reshape(b, c, h * w).float(), dim=-1).view(b, c, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        return torch.cat([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], dim=1)


class LearntKeypoints(nn.Module):
    """(B, C, H, W) -> (B, 2K): K keypoint maps (a 1x1 conv) through a softmax with a learnt temperature.

    A softmax over normalised features is flat (logits of about unit scale), so its keypoint moves
    little with the object; the conv's logits, unnormalised, and the temperature can make it sharp.
    """

    def __init__(self, channels: int, count: int):
        super().__init__()
        self.maps = nn.Conv2d(channels, count, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.softmax = SpatialSoftmax()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.softmax(self.maps(x.float()) / self.log_temperature.exp())


def pixel_coordinates(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, 2, H, W): each pixel's column and row, from -1 to 1 across the image."""
    b, _, h, w = x.shape
    ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
    xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
    grid = torch.stack([xs.expand(h, w), ys[:, None].expand(h, w)])
    return grid.expand(b, 2, h, w)


class VisionEncoder(nn.Module):
    """uint8 (B, H, W, 3) -> (B, cfg.visual_dim). Augments only in training mode.

    The CNN ends in pooling (keypoints + global average), so its output does not depend on the
    input size: `image_size=None` accepts any size (one encoder shared by cameras of different
    sizes); a size makes it check its inputs.
    """

    def __init__(self, cfg: VisionConfig, image_size: tuple[int, int] | None):
        super().__init__()
        if not cfg.channels:
            raise UsageError("vision.channels: expected at least one conv stage")
        self.image_size = tuple(image_size) if image_size else None
        self.visual_dim = cfg.visual_dim
        self.augment = ImageAugmentation(self.image_size, cfg.shift_pixels, cfg.color_jitter)
        self.coord_channels = cfg.coord_channels
        chans = (5 if cfg.coord_channels else 3,) + tuple(cfg.channels)
        self.stages = nn.Sequential(*[ConvStage(a, b, cfg.activation) for a, b in zip(chans[:-1], chans[1:])])
        self.keypoint_stage = cfg.keypoint_stage % len(cfg.channels)
        read = cfg.channels[self.keypoint_stage]
        self.keypoints = LearntKeypoints(read, cfg.keypoints) if cfg.keypoints else SpatialSoftmax()
        # keypoints (where: of the keypoint stage's map) + global average (what: of the last map)
        self.out = nn.Linear(2 * (cfg.keypoints or read) + chans[-1], cfg.visual_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = to_float_image(images)
        if self.image_size is not None and tuple(x.shape[2:]) != self.image_size:
            raise UsageError(f"images: expected {self.image_size[0]}x{self.image_size[1]} pixels, "
                             f"got {x.shape[2]}x{x.shape[3]}")
        x = (self.augment(x) - 0.5) / 0.5
        if self.coord_channels:
            x = torch.cat([x, pixel_coordinates(x)], dim=1)
        for index, stage in enumerate(self.stages):
            x = stage(x)
            if index == self.keypoint_stage:
                where = self.keypoints(x)
        pooled = torch.cat([where, x.float().mean(dim=(2, 3))], dim=1)
        return self.out(pooled)
