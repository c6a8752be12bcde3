"""No refinement: the policy executes the decoded chunk as it is."""

from __future__ import annotations

import torch

from arpctl.config import HeadConfig
from arpctl.heads.base import RefinementHead


class NoRefinement(RefinementHead):
    """Zero residual, no parameters.

    `loss` is a zero tensor that does not require grad: adding it to the prior's loss changes
    nothing, and a caller must not call backward() on it alone.
    """

    name = "none"

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, cfg: HeadConfig):
        super().__init__()

    @property
    def passes_per_sample(self) -> int:
        return 0

    def loss(self, cond: torch.Tensor, base: torch.Tensor, residual: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        return torch.zeros((), device=cond.device), {}

    def sample(self, cond: torch.Tensor, base: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        return torch.zeros_like(base)
