"""One-shot regression head: residual = R(cond, base), trained with MSE."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from arpctl.config import HeadConfig
from arpctl.heads.base import RefinementHead, ResidualNet


class MLPHead(RefinementHead):
    name = "mlp"

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, cfg: HeadConfig):
        super().__init__()
        self.net = ResidualNet(cond_dim, horizon, action_dim, cfg.hidden, cfg.layers,
                               with_input=False, with_time=False)

    @property
    def passes_per_sample(self) -> int:
        return 1

    def loss(self, cond: torch.Tensor, base: torch.Tensor, residual: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        mse = F.mse_loss(self.net(self.net.embed_context(cond, base)), residual)
        return mse, {"refine_mse": mse.item()}

    def sample(self, cond: torch.Tensor, base: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        return self.net(self.net.embed_context(cond, base))
