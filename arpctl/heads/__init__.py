"""Refinement heads: predict the residual between the ground-truth and the decoded action chunk."""

from __future__ import annotations

from arpctl.config import HeadConfig
from arpctl.util.errors import UsageError
from arpctl.heads.base import RefinementHead
from arpctl.heads.ddpm import DDPMHead
from arpctl.heads.flow import FlowHead
from arpctl.heads.irh import IterativeResidualHead
from arpctl.heads.mlp import MLPHead
from arpctl.heads.none import NoRefinement

HEADS: dict[str, type[RefinementHead]] = {
    "none": NoRefinement,
    "mlp": MLPHead,
    "irh": IterativeResidualHead,
    "ddpm": DDPMHead,
    "flow": FlowHead,
}


def build_head(name: str, cond_dim: int, horizon: int, action_dim: int, cfg: HeadConfig) -> RefinementHead:
    if name not in HEADS:
        raise UsageError(f"--head: expected one of {', '.join(HEADS)}, got {name!r}")
    return HEADS[name](cond_dim, horizon, action_dim, cfg)
