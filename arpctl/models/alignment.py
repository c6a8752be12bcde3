"""Visual-action alignment (ARP, section III): symmetric InfoNCE between projected action latents
and visual embeddings, with the other samples of the batch as negatives.

The action latent is detached inside, so alignment never changes the tokenizer: it trains only
the projectors and the vision encoder, pulling visual features towards the skill they precede.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from arpctl.util.distributed import gather_shards
from arpctl.util.errors import UsageError


def projector(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.GELU(), nn.Linear(hidden, out_dim))


class Alignment(nn.Module):
    def __init__(self, latent_dim: int, visual_dim: int, proj_dim: int = 64, temperature: float = 0.1,
                 hidden: int = 256):
        super().__init__()
        if latent_dim < 1 or visual_dim < 1:
            raise UsageError(f"alignment needs latent and visual embeddings, got sizes {latent_dim} and "
                             f"{visual_dim} (no camera?)")
        if temperature <= 0:
            raise UsageError(f"align temperature: expected > 0, got {temperature}")
        self.latent_dim, self.visual_dim, self.temperature = latent_dim, visual_dim, temperature
        self.g_q = projector(latent_dim, hidden, proj_dim)
        self.g_k = projector(visual_dim, hidden, proj_dim)

    def similarities(self, latent: torch.Tensor, visual: torch.Tensor) -> torch.Tensor:
        """(B, N, D), (B, E) -> (B, B) cosine / tau; row i is action latent i against every image.

        In a data-parallel step B is the global batch: every rank's samples are negatives.
        """
        x = latent.detach().flatten(1)
        if x.shape[1] != self.latent_dim or visual.ndim != 2 or visual.shape[1] != self.visual_dim:
            raise UsageError(f"alignment: expected latent (B, N*D = {self.latent_dim}) and visual "
                             f"(B, {self.visual_dim}), got {tuple(latent.shape)} and {tuple(visual.shape)}")
        q = self.g_q(x)
        k = self.g_k(visual)
        # cosine / 0.1 in bfloat16 keeps ~3 digits: the logits are computed in float32
        with torch.autocast(device_type=q.device.type, enabled=False):
            q = gather_shards(F.normalize(q.float(), dim=-1))
            k = gather_shards(F.normalize(k.float(), dim=-1))
            return q @ k.t() / self.temperature

    def forward(self, latent: torch.Tensor, visual: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        logits = self.similarities(latent, visual)
        labels = torch.arange(len(logits), device=logits.device)
        loss = 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels))
        top1 = (logits.detach().argmax(dim=1) == labels).float().mean()
        return loss, {"align_loss": float(loss.detach()), "retrieval_top1": float(top1)}
