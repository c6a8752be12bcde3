"""One-shot regression head: residual = R(cond, base), trained with MSE (or L1: head.loss)."""

from __future__ import annotations

import torch

from arpctl.config import HeadConfig
from arpctl.heads.base import RefinementHead, ResidualNet, residual_error


class MLPHead(RefinementHead):
    name = "mlp"

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, cfg: HeadConfig):
        super().__init__()
        self.net = ResidualNet(cond_dim, horizon, action_dim, cfg.hidden, cfg.layers,
                               with_input=False, with_time=False)
        self.loss_name = cfg.loss
        self.error = residual_error(cfg.loss)

    @property
    def passes_per_sample(self) -> int:
        return 1

    def loss(self, cond: torch.Tensor, base: torch.Tensor, residual: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        error = self.error(self.net(self.net.embed_context(cond, base)), residual)
        return error, {f"refine_{self.loss_name}": error.item()}

    def sample(self, cond: torch.Tensor, base: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        return self.net(self.net.embed_context(cond, base))
