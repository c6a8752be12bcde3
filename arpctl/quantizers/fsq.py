"""Finite scalar quantization (Mentzer et al. 2023): round each bounded latent dim to a few levels."""

from __future__ import annotations

import math

import torch

from arpctl.util.errors import UsageError
from arpctl.quantizers.base import Quantizer, QuantizerOutput, codebook_usage


def round_ste(x: torch.Tensor) -> torch.Tensor:
    """Round in the forward pass, identity gradient in the backward pass."""
    return x + (x.round() - x).detach()


class FSQ(Quantizer):
    """Implicit codebook: dim d takes `levels[d]` values; index = mixed-radix number of the levels."""

    def __init__(self, levels: tuple[int, ...] | list[int], eps: float = 1e-3):
        super().__init__()
        if not levels or any(level < 2 for level in levels):
            raise UsageError(f"fsq_levels: every level must be >= 2, got {list(levels)}")
        self.levels_list = [int(level) for level in levels]
        self.dim = len(self.levels_list)
        self.codebook_size = math.prod(self.levels_list)
        self.eps = eps
        levels_t = torch.tensor(self.levels_list, dtype=torch.float32)
        basis = torch.cumprod(torch.tensor([1] + self.levels_list[:-1], dtype=torch.int64), dim=0)
        self.register_buffer("levels", levels_t, persistent=False)
        self.register_buffer("basis", basis, persistent=False)
        self.register_buffer("half_width", torch.floor(levels_t / 2), persistent=False)

    def bound(self, z: torch.Tensor) -> torch.Tensor:
        """tanh into (-L/2, L/2); even L get a half-level offset so rounding yields exactly L values."""
        half_l = (self.levels - 1) * (1 + self.eps) / 2
        offset = torch.where(self.levels % 2 == 0, 0.5, 0.0)
        shift = torch.atanh(offset / half_l)
        return torch.tanh(z + shift) * half_l - offset

    def forward(self, latent: torch.Tensor) -> QuantizerOutput:
        with torch.autocast(device_type=latent.device.type, enabled=False):
            z = self._check_latent(latent)
            levels_int = round_ste(self.bound(z))              # integers in [-floor(L/2), ceil(L/2) - 1]
            codes = levels_int / self.half_width               # in [-1, 1]
            indices = self._indices(levels_int.detach())
        return QuantizerOutput(codes, indices, latent.new_zeros((), dtype=torch.float32),
                               codebook_usage(indices, self.codebook_size))

    def _indices(self, levels_int: torch.Tensor) -> torch.Tensor:
        digits = (levels_int + self.half_width).round().long()
        return (digits * self.basis).sum(dim=-1)

    def decode_indices(self, indices: torch.Tensor) -> torch.Tensor:
        digits = (indices.long()[..., None] // self.basis) % self.levels.long()
        return (digits.float() - self.half_width) / self.half_width

    def neighbour_grid(self) -> torch.Tensor:
        """The digits themselves: one level up or down is 1 apart in every dimension."""
        return self.code_table() * self.half_width

    def near_miss(self, indices: torch.Tensor) -> torch.Tensor:
        """One random dimension moved one level up or down (down at the top level, up at the bottom)."""
        levels = self.levels.long()
        digits = (indices.long()[..., None] // self.basis) % levels
        dim = torch.randint(0, self.dim, indices.shape, device=indices.device)
        step = torch.randint(0, 2, indices.shape, device=indices.device) * 2 - 1
        digit = digits.gather(-1, dim[..., None]).squeeze(-1)
        top = levels[dim] - 1
        step = torch.where(digit + step > top, -1, torch.where(digit + step < 0, 1, step))
        return indices.long() + step * self.basis[dim]
