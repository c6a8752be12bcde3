"""Observation encoder: camera frames + proprioception of the last h steps -> prior context tokens.

Tokens are ordered frame by frame, oldest first: [camera_1 .. camera_k, proprio] per frame, so
n_ctx = history * (len(cameras) + (state_dim > 0)). Each token gets a learned type embedding
(which camera, or proprio) and a learned frame embedding. `visual`, the embedding alignment uses,
is the current (last) frame's CNN output averaged over cameras: (B, vision_cfg.visual_dim), or
(B, 0) when there is no camera.

Cameras may differ in size (a wrist camera beside a scene camera): each is fed at its own size.
The CNN ends in pooling, so one shared CNN serves every size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence, Union

import torch
import torch.nn as nn

from arpctl.config import VisionConfig
from arpctl.util.errors import UsageError
from arpctl.models.vision import VisionEncoder


@dataclass
class ObsFeatures:
    tokens: torch.Tensor     # (B, n_ctx, dim)
    visual: torch.Tensor     # (B, visual_dim), current frame


ImageSizes = Union[tuple[int, int], Mapping[str, Sequence[int]]]


class ObservationEncoder(nn.Module):
    """`image_size`: one (height, width) for every camera, or {camera: (height, width)}."""

    def __init__(self, cameras: list[str], image_size: ImageSizes, state_dim: int, history: int,
                 cfg: VisionConfig, dim: int | None = None):
        super().__init__()
        if not cameras and state_dim <= 0:
            raise UsageError("observation encoder: no camera and no state, nothing to encode")
        if history < 1:
            raise UsageError(f"--history: expected >= 1, got {history}")
        self.cameras = list(cameras)
        self.image_sizes = self._sizes(self.cameras, image_size)
        self.state_dim, self.history = state_dim, history
        self.dim = dim or cfg.visual_dim
        self.visual_dim = cfg.visual_dim if self.cameras else 0
        if cfg.shared_cameras:
            sizes = set(self.image_sizes.values())
            # one size: the shared CNN checks it; several: each camera is checked here instead
            shared = VisionEncoder(cfg, next(iter(sizes)) if len(sizes) == 1 else None) if self.cameras else None
            self.vision = nn.ModuleDict({"shared": shared}) if shared is not None else nn.ModuleDict()
        else:
            self.vision = nn.ModuleDict({self._key(c): VisionEncoder(cfg, self.image_sizes[c]) for c in self.cameras})
        self.image_proj = nn.Linear(cfg.visual_dim, self.dim) if self.cameras else None
        self.proprio = (nn.Sequential(nn.Linear(state_dim, cfg.state_dim_hidden), nn.Mish(),
                                      nn.Linear(cfg.state_dim_hidden, self.dim)) if state_dim > 0 else None)
        self.state_dropout = cfg.state_dropout
        self.tokens_per_frame = len(self.cameras) + (1 if state_dim > 0 else 0)
        self.n_ctx = history * self.tokens_per_frame
        self.type_embed = nn.Parameter(torch.randn(self.tokens_per_frame, self.dim) * 0.02)
        self.frame_embed = nn.Parameter(torch.randn(history, 1, self.dim) * 0.02)

    @staticmethod
    def _sizes(cameras: list[str], image_size: ImageSizes) -> dict[str, tuple[int, int]]:
        if not isinstance(image_size, Mapping):
            return {c: (int(image_size[0]), int(image_size[1])) for c in cameras}
        missing = [c for c in cameras if c not in image_size]
        if missing:
            raise UsageError(f"observation encoder: no image size for camera(s) {', '.join(missing)}")
        return {c: (int(image_size[c][0]), int(image_size[c][1])) for c in cameras}

    @property
    def image_size(self) -> tuple[int, int]:
        """The first camera's (height, width); see image_sizes for each camera's."""
        return next(iter(self.image_sizes.values()), (0, 0))

    @staticmethod
    def _key(camera: str) -> str:
        return "cam_" + camera.replace(".", "_")   # ModuleDict keys cannot contain dots

    def _encoder_for(self, camera: str) -> VisionEncoder:
        return self.vision["shared"] if "shared" in self.vision else self.vision[self._key(camera)]

    def forward(self, images: dict[str, torch.Tensor], states: torch.Tensor | None) -> ObsFeatures:
        batch = self._batch_size(images, states)
        per_frame = []   # (B, h, tokens_per_frame, dim) pieces
        camera_embeddings = []
        for camera in self.cameras:
            frames = self._check_images(images, camera, batch)
            emb = self._encoder_for(camera)(frames.reshape(batch * self.history, *frames.shape[2:]))
            emb = emb.view(batch, self.history, -1)
            camera_embeddings.append(emb[:, -1])
            per_frame.append(self.image_proj(emb))
        if self.proprio is not None:
            per_frame.append(self._drop_states(self.proprio(self._check_states(states, batch))))
        tokens = torch.stack(per_frame, dim=2) + self.type_embed + self.frame_embed
        if camera_embeddings:
            visual = torch.stack(camera_embeddings, dim=0).mean(dim=0)
        else:
            visual = tokens.new_zeros(batch, 0)
        return ObsFeatures(tokens.reshape(batch, self.n_ctx, self.dim), visual)

    def _drop_states(self, state_tokens: torch.Tensor) -> torch.Tensor:
        """Training only: zero the proprio tokens (every frame) of a `state_dropout` share of the samples.

        With 10 demos the state alone tells which demo and which step a sample is, and the previous
        frame's hand position in it gives the current velocity, which predicts the next action: a policy
        can copy that and ignore the camera (the copycat problem). Without the state on some samples it
        has to read the image."""
        if not (self.training and self.state_dropout > 0):
            return state_tokens
        keep = torch.rand(state_tokens.shape[0], 1, 1, device=state_tokens.device) >= self.state_dropout
        return state_tokens * keep.to(state_tokens.dtype)

    def _batch_size(self, images: dict[str, torch.Tensor], states: torch.Tensor | None) -> int:
        if self.cameras:
            if self.cameras[0] not in images:
                raise UsageError(f"images: missing camera {self.cameras[0]!r} (have {sorted(images)})")
            return images[self.cameras[0]].shape[0]
        if states is None:
            raise UsageError(f"states: expected (B, {self.history}, {self.state_dim}), got none")
        return states.shape[0]

    def _check_images(self, images: dict[str, torch.Tensor], camera: str, batch: int) -> torch.Tensor:
        if camera not in images:
            raise UsageError(f"images: missing camera {camera!r} (have {sorted(images)})")
        frames = images[camera]
        expected = (batch, self.history, *self.image_sizes[camera], 3)
        if tuple(frames.shape) != expected or frames.dtype != torch.uint8:
            raise UsageError(f"images[{camera!r}]: expected uint8 {expected}, got {frames.dtype} {tuple(frames.shape)}")
        return frames

    def _check_states(self, states: torch.Tensor | None, batch: int) -> torch.Tensor:
        expected = (batch, self.history, self.state_dim)
        if states is None or tuple(states.shape) != expected:
            got = None if states is None else tuple(states.shape)
            raise UsageError(f"states: expected {expected}, got {got}")
        return states.float()
