"""Lookup-free quantization (MAGVIT-v2, Yu et al. 2023): each latent dim becomes one bit, sign(x).

The entropy penalty (mean per-sample entropy minus the entropy of the batch-average code
distribution) makes each latent confident about its code while the batch spreads over the codebook.
Code probabilities are a softmax over all 2**bits codes of inv_temperature * -||x - c||^2.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from arpctl.util.errors import UsageError
from arpctl.quantizers.base import Quantizer, QuantizerOutput, codebook_usage


def entropy(probs: torch.Tensor) -> torch.Tensor:
    return -(probs * torch.log(probs.clamp(min=1e-12))).sum(dim=-1)


class LFQ(Quantizer):
    def __init__(self, bits: int, entropy_weight: float = 0.1, inv_temperature: float = 100.0,
                 commitment: float = 0.25):
        super().__init__()
        # The entropy term materialises (B*N, 2**bits) probabilities.
        if not 1 <= bits <= 16:
            raise UsageError(f"lfq_bits: expected 1..16, got {bits}")
        self.dim, self.codebook_size = bits, 2 ** bits
        self.entropy_weight, self.inv_temperature, self.commitment = entropy_weight, inv_temperature, commitment
        # bit d has weight 2**(bits-1-d): the first latent dim is the most significant bit
        self.register_buffer("bit_values", 2 ** torch.arange(bits - 1, -1, -1), persistent=False)
        all_codes = (torch.arange(self.codebook_size)[:, None] // self.bit_values) % 2
        self.register_buffer("all_codes", all_codes.float() * 2 - 1, persistent=False)

    def forward(self, latent: torch.Tensor) -> QuantizerOutput:
        with torch.autocast(device_type=latent.device.type, enabled=False):
            z = self._check_latent(latent)
            positive = z > 0
            hard = torch.where(positive, 1.0, -1.0)
            codes = z + (hard - z).detach()
            indices = (positive.long() * self.bit_values).sum(dim=-1)
            aux = self.commitment * F.mse_loss(z, hard)
            if self.training and self.entropy_weight > 0:
                aux = aux + self.entropy_weight * self._entropy_penalty(z.reshape(-1, self.dim))
        return QuantizerOutput(codes, indices, aux, codebook_usage(indices, self.codebook_size))

    def _entropy_penalty(self, flat: torch.Tensor) -> torch.Tensor:
        # -||x - c||^2 = 2 x.c + const over codes, and the constant cancels in the softmax
        probs = torch.softmax(2 * self.inv_temperature * flat @ self.all_codes.t(), dim=-1)
        return entropy(probs).mean() - entropy(probs.mean(dim=0))

    def decode_indices(self, indices: torch.Tensor) -> torch.Tensor:
        bits = (indices.long()[..., None] // self.bit_values) % 2
        return bits.float() * 2 - 1

    def neighbour_grid(self) -> torch.Tensor:
        """Bits of 0 / 1: one flipped bit is 1 apart."""
        return self.all_codes / 2

    def near_miss(self, indices: torch.Tensor) -> torch.Tensor:
        """One random bit flipped."""
        bit = self.bit_values[torch.randint(0, self.dim, indices.shape, device=indices.device)]
        return indices.long() ^ bit
