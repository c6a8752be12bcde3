"""Stage I skill tokenizer (QueST design): causal encoder -> quantizer -> chunk decoder.

Encoder: Linear(d_a -> width), causal strided Conv1d blocks, causal transformer, Linear -> quantizer dim.
Each conv is left-padded by (kernel - stride), so output j of a stride-s conv sees inputs up to
j*s + s - 1: token i of the whole stack sees actions 0 .. (i+1)*downsample - 1 (its own block and
the past, never a later block). The norm is a per-step LayerNorm over channels: QueST's GroupNorm
pools statistics over time, which leaks the future into every latent.

Decoder: H fixed sinusoidal queries, causal self-attention, cross-attention to the projected codes
(+ positions). "obs-cond" adds the projected observation embedding as one more memory token.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from arpctl.config import TokenizerConfig
from arpctl.util.errors import UsageError
from arpctl.models.layers import Block, Mish, sinusoidal_positions
from arpctl.quantizers import QuantizerOutput, build_quantizer


@dataclass
class TokenizerOutput:
    recon: torch.Tensor          # (B, H, d_a)
    latent: torch.Tensor         # (B, N, D) pre-quantization (what alignment uses)
    quant: QuantizerOutput


class CausalConvBlock(nn.Module):
    """Strided Conv1d that never sees a later block of inputs, per-step LayerNorm, Mish."""

    def __init__(self, width: int, kernel: int, stride: int):
        super().__init__()
        if kernel < stride:
            raise UsageError(f"conv_kernels: kernel {kernel} is smaller than its stride {stride}, "
                             f"which would skip actions")
        self.pad = nn.ConstantPad1d((kernel - stride, 0), 0.0)
        self.conv = nn.Conv1d(width, width, kernel, stride=stride)
        self.norm = nn.LayerNorm(width)
        self.act = Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, width, T) -> (B, width, T // stride)."""
        y = self.conv(self.pad(x))
        return self.act(self.norm(y.transpose(1, 2))).transpose(1, 2)


class SkillEncoder(nn.Module):
    def __init__(self, cfg: TokenizerConfig, out_dim: int):
        super().__init__()
        if len(cfg.conv_kernels) != len(cfg.conv_strides):
            raise UsageError(f"conv_kernels {list(cfg.conv_kernels)} and conv_strides "
                             f"{list(cfg.conv_strides)} must have the same length")
        self.input = nn.Linear(cfg.action_dim, cfg.width)
        self.convs = nn.Sequential(*[CausalConvBlock(cfg.width, k, s)
                                     for k, s in zip(cfg.conv_kernels, cfg.conv_strides)])
        self.blocks = nn.ModuleList([Block(cfg.width, cfg.heads, cfg.dropout) for _ in range(cfg.encoder_layers)])
        self.norm = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, out_dim)
        self.register_buffer("positions", sinusoidal_positions(cfg.horizon // cfg.downsample, cfg.width),
                             persistent=False)

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        x = self.convs(self.input(actions).transpose(1, 2)).transpose(1, 2)
        x = x + self.positions
        for block in self.blocks:
            x = block(x, causal=True)
        return self.head(self.norm(x))


class SkillDecoder(nn.Module):
    """Codes (B, N, D) [+ obs_emb (B, obs_dim)] -> actions (B, H, d_a)."""

    def __init__(self, cfg: TokenizerConfig, code_dim: int, obs_dim: int = 0):
        super().__init__()
        self.obs_dim = obs_dim
        self.code_proj = nn.Linear(code_dim, cfg.width)
        self.obs_proj = nn.Linear(obs_dim, cfg.width) if obs_dim > 0 else None
        self.blocks = nn.ModuleList([Block(cfg.width, cfg.heads, cfg.dropout, cross=True)
                                     for _ in range(cfg.decoder_layers)])
        self.norm = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, cfg.action_dim)
        self.register_buffer("queries", sinusoidal_positions(cfg.horizon, cfg.width), persistent=False)
        self.register_buffer("code_positions", sinusoidal_positions(cfg.horizon // cfg.downsample, cfg.width),
                             persistent=False)

    def forward(self, codes: torch.Tensor, obs_emb: torch.Tensor | None = None) -> torch.Tensor:
        memory = self.code_proj(codes) + self.code_positions
        if self.obs_proj is not None:
            memory = torch.cat([self.obs_proj(self._check_obs(obs_emb, len(codes)))[:, None], memory], dim=1)
        x = self.queries.expand(len(codes), -1, -1)
        for block in self.blocks:
            x = block(x, context=memory, causal=True)
        return self.head(self.norm(x))

    def _check_obs(self, obs_emb: torch.Tensor | None, batch: int) -> torch.Tensor:
        if obs_emb is None:
            raise UsageError(f"the obs-cond decoder needs obs_emb of shape (B, {self.obs_dim}), got none")
        if tuple(obs_emb.shape) != (batch, self.obs_dim):
            raise UsageError(f"obs_emb: expected shape ({batch}, {self.obs_dim}), got {tuple(obs_emb.shape)}")
        return obs_emb


class SkillTokenizer(nn.Module):
    def __init__(self, cfg: TokenizerConfig, obs_dim: int = 0):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.quantizer = build_quantizer(cfg)
        obs_dim = obs_dim or cfg.obs_dim
        if cfg.decoder == "obs-cond" and obs_dim <= 0:
            raise UsageError("--decoder obs-cond needs the observation embedding size (obs_dim > 0)")
        self.encoder = SkillEncoder(cfg, self.quantizer.dim)
        self.decoder = SkillDecoder(cfg, self.quantizer.dim, obs_dim if cfg.decoder == "obs-cond" else 0)

    @property
    def codebook_size(self) -> int:
        return self.quantizer.codebook_size

    @property
    def num_tokens(self) -> int:
        return self.cfg.horizon // self.cfg.downsample

    def _check_actions(self, actions: torch.Tensor) -> None:
        expected = (self.cfg.horizon, self.cfg.action_dim)
        if actions.ndim != 3 or tuple(actions.shape[1:]) != expected:
            raise UsageError(f"actions: expected shape (B, {expected[0]}, {expected[1]}), got {tuple(actions.shape)}")

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, H, d_a) -> pre-quantization latent (B, N, D); token i depends on actions < (i+1)*downsample."""
        self._check_actions(actions)
        return self.encoder(actions)

    def forward(self, actions: torch.Tensor, obs_emb: torch.Tensor | None = None) -> TokenizerOutput:
        latent = self.encode(actions)
        quant = self.quantizer(latent)
        return TokenizerOutput(self.decoder(quant.codes, obs_emb), latent, quant)

    def decode_indices(self, indices: torch.Tensor, obs_emb: torch.Tensor | None = None) -> torch.Tensor:
        if indices.ndim != 2 or indices.shape[1] != self.num_tokens:
            raise UsageError(f"indices: expected shape (B, {self.num_tokens}), got {tuple(indices.shape)}")
        if int(indices.min()) < 0 or int(indices.max()) >= self.codebook_size:
            raise UsageError(f"indices: expected values in [0, {self.codebook_size}), "
                             f"got {int(indices.min())}..{int(indices.max())}")
        return self.decoder(self.quantizer.decode_indices(indices), obs_emb)

    @torch.no_grad()
    def tokenize(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, H, d_a) -> indices (B, N); never updates a VQ codebook (no_grad)."""
        return self.quantizer(self.encode(actions)).indices
