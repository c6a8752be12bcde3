"""Vector quantization with an EMA codebook (van den Oord et al. 2017; Razavi et al. 2019).

The codebook is a buffer, not a parameter: it moves only by exponential moving averages of the
latents assigned to each code, so the optimiser never touches it. It is initialised by k-means++
on the first training batch, and codes unused for `dead_code_steps` training steps in a row are
restarted at random latents of the current batch (otherwise they stay dead forever).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from arpctl.util.errors import UsageError
from arpctl.quantizers.base import Quantizer, QuantizerOutput, codebook_usage


def squared_distances(x: torch.Tensor, codebook: torch.Tensor) -> torch.Tensor:
    """(M, D), (K, D) -> (M, K) squared L2 distances."""
    return (x.pow(2).sum(1, keepdim=True) - 2 * x @ codebook.t() + codebook.pow(2).sum(1)[None]).clamp(min=0)


def kmeans_plus_plus(x: torch.Tensor, k: int) -> torch.Tensor:
    """k seeds from the rows of x, each drawn with probability proportional to its squared distance
    to the nearest seed so far. With fewer distinct rows than k, the rest repeat rows (restarts fix them)."""
    seeds = [x[torch.randint(len(x), (1,)).item()]]
    nearest = squared_distances(x, seeds[0][None]).squeeze(1)
    for _ in range(1, k):
        total = nearest.sum()
        if total <= 0:
            pick = torch.randint(len(x), (1,)).item()
        else:
            pick = torch.multinomial(nearest / total, 1).item()
        seeds.append(x[pick])
        nearest = torch.minimum(nearest, squared_distances(x, x[pick][None]).squeeze(1))
    return torch.stack(seeds)


class VQ(Quantizer):
    def __init__(self, codebook_size: int, dim: int, decay: float = 0.8, commitment: float = 1.0,
                 dead_code_steps: int = 16, eps: float = 1e-5):
        super().__init__()
        if codebook_size < 2 or dim < 1:
            raise UsageError(f"vq: expected codebook size >= 2 and dim >= 1, got {codebook_size} and {dim}")
        if not 0.0 <= decay < 1.0:
            raise UsageError(f"vq_decay: expected 0 <= decay < 1, got {decay}")
        self.codebook_size, self.dim = codebook_size, dim
        self.decay, self.commitment = decay, commitment
        self.dead_code_steps, self.eps = dead_code_steps, eps
        self.register_buffer("codebook", torch.randn(codebook_size, dim))
        self.register_buffer("cluster_size", torch.ones(codebook_size))
        self.register_buffer("embed_sum", self.codebook.clone())
        self.register_buffer("steps_unused", torch.zeros(codebook_size, dtype=torch.int64))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    def forward(self, latent: torch.Tensor) -> QuantizerOutput:
        with torch.autocast(device_type=latent.device.type, enabled=False):
            z = self._check_latent(latent)
            flat = z.reshape(-1, self.dim)
            # Learning happens only in a training step; tokenize() under no_grad leaves the codebook alone.
            learning = self.training and torch.is_grad_enabled()
            if learning and not bool(self.initialised):
                self._initialise(flat.detach())
            indices = squared_distances(flat.detach(), self.codebook).argmin(dim=1)
            if learning:
                self._ema_update(flat.detach(), indices)
            # after the update, so that decode_indices(indices) returns exactly these codes
            quantized = self.codebook[indices].view_as(z)
            aux = self.commitment * F.mse_loss(z, quantized)   # quantized is a buffer: no grad to it
            codes = z + (quantized - z).detach()
            indices = indices.view(z.shape[:2])
        return QuantizerOutput(codes, indices, aux, codebook_usage(indices, self.codebook_size))

    def decode_indices(self, indices: torch.Tensor) -> torch.Tensor:
        return self.codebook[indices.long()]

    NEIGHBOURS = 4

    @torch.no_grad()
    def neighbour_grid(self) -> torch.Tensor:
        """The codebook scaled by its mean nearest-neighbour distance (cached as _nearest_codes is)."""
        cached = getattr(self, "_grid", None)
        if cached is None or not torch.equal(cached[0], self.codebook):
            distances = squared_distances(self.codebook, self.codebook)
            distances.fill_diagonal_(float("inf"))
            scale = distances.min(dim=1).values.sqrt().mean().clamp_min(1e-8)
            cached = (self.codebook.clone(), self.codebook / scale)
            self._grid = cached
        return cached[1]

    @torch.no_grad()
    def near_miss(self, indices: torch.Tensor) -> torch.Tensor:
        """One of the code's NEIGHBOURS nearest other codes (Euclidean), at random."""
        nearest = self._nearest_codes()
        pick = torch.randint(0, nearest.shape[1], indices.shape, device=indices.device)
        return nearest[indices.long(), pick]

    def _nearest_codes(self) -> torch.Tensor:
        """(codebook_size, k) neighbour table, rebuilt only when the codebook changed: in Stage II it is
        frozen, and the K x K distances cost ~9 ms a step at K = 1024."""
        cached = getattr(self, "_neighbours", None)
        if cached is None or not torch.equal(cached[0], self.codebook):
            distances = squared_distances(self.codebook, self.codebook)
            distances.fill_diagonal_(float("inf"))
            k = min(self.NEIGHBOURS, self.codebook_size - 1)
            cached = (self.codebook.clone(), distances.topk(k, dim=1, largest=False).indices)
            self._neighbours = cached
        return cached[1]

    @torch.no_grad()
    def _initialise(self, flat: torch.Tensor) -> None:
        self.codebook.copy_(kmeans_plus_plus(flat, self.codebook_size))
        self.embed_sum.copy_(self.codebook)
        self.cluster_size.fill_(1.0)
        self.initialised.fill_(True)

    @torch.no_grad()
    def _ema_update(self, flat: torch.Tensor, indices: torch.Tensor) -> None:
        counts = torch.bincount(indices, minlength=self.codebook_size).float()
        sums = torch.zeros_like(self.embed_sum).index_add_(0, indices, flat)
        self.cluster_size.mul_(self.decay).add_(counts, alpha=1 - self.decay)
        self.embed_sum.mul_(self.decay).add_(sums, alpha=1 - self.decay)
        # Laplace smoothing keeps rarely used codes from dividing by ~0.
        n = self.cluster_size.sum()
        smoothed = (self.cluster_size + self.eps) / (n + self.codebook_size * self.eps) * n
        self.codebook.copy_(self.embed_sum / smoothed[:, None])
        self.steps_unused.add_(1).masked_fill_(counts > 0, 0)
        self._restart_dead_codes(flat)

    def _restart_dead_codes(self, flat: torch.Tensor) -> None:
        dead = (self.steps_unused >= self.dead_code_steps).nonzero().squeeze(1)
        if dead.numel() == 0:
            return
        picks = flat[torch.randint(len(flat), (dead.numel(),), device=flat.device)]
        self.codebook[dead] = picks
        self.embed_sum[dead] = picks
        self.cluster_size[dead] = 1.0
        self.steps_unused[dead] = 0
