"""The interface every quantizer implements, and the codebook-usage statistics they share."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from arpctl.util.errors import UsageError


@dataclass
class QuantizerOutput:
    codes: torch.Tensor          # (B, N, D) float32, straight-through: gradients reach the latent
    indices: torch.Tensor        # (B, N) int64 in [0, codebook_size)
    aux_loss: torch.Tensor       # scalar: commitment / entropy terms (zero for FSQ)
    logs: dict[str, float]       # at least "perplexity" and "usage"


class Quantizer(nn.Module):
    """Maps a latent (B, N, dim) to discrete codes; subclasses set `dim` and `codebook_size`.

    Quantizers compute in float32 with autocast off: rounding, codebook distances and the LFQ
    softmax at inverse temperature 100 lose too much in bfloat16.
    """

    dim: int
    codebook_size: int

    def forward(self, latent: torch.Tensor) -> QuantizerOutput:
        raise NotImplementedError

    def decode_indices(self, indices: torch.Tensor) -> torch.Tensor:
        """(B, N) int64 -> codes (B, N, dim), the same values forward() returns for those indices."""
        raise NotImplementedError

    def near_miss(self, indices: torch.Tensor) -> torch.Tensor:
        """Each index replaced by a random neighbouring code: the kind of mistake a prior makes on an
        unseen observation (measured with FSQ: 79% of its wrong tokens were one level off)."""
        raise NotImplementedError

    def code_table(self) -> torch.Tensor:
        """(codebook_size, dim) float32: every code's vector, as decode_indices gives it."""
        return self.decode_indices(torch.arange(self.codebook_size, device=self._device()))

    def neighbour_grid(self) -> torch.Tensor:
        """(codebook_size, dim): the codes placed so that a neighbouring code (one near_miss away) lies
        about 1 apart. The prior's code smoothing measures how far a code is from the target in it."""
        raise NotImplementedError

    def _device(self) -> torch.device:
        return next(iter(self.buffers())).device

    def _check_latent(self, latent: torch.Tensor) -> torch.Tensor:
        if latent.ndim != 3 or latent.shape[-1] != self.dim:
            raise UsageError(f"{type(self).__name__}: expected a latent of shape (B, N, {self.dim}), "
                             f"got {tuple(latent.shape)}")
        return latent.float()


def codebook_usage(indices: torch.Tensor, codebook_size: int) -> dict[str, float]:
    """Perplexity (exp of the entropy of the code histogram) and the fraction of codes used."""
    counts = torch.bincount(indices.detach().reshape(-1), minlength=codebook_size).float()
    probs = counts / counts.sum().clamp(min=1.0)
    entropy = -(probs * torch.log(probs.clamp(min=1e-12))).sum()
    return {"perplexity": float(entropy.exp()), "usage": float((counts > 0).float().mean())}
