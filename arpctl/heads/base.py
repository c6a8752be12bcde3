"""The refinement-head interface and the network every head shares.

A head predicts the residual da = a_gt - a_base of one action chunk from the prior's context
summary `cond` (B,C) and the decoded base chunk `base` (B,H,d). Iterative heads (irh, ddpm, flow)
also feed back their current estimate x (B,H,d) and a time in [0, 1].
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

TIME_FEATURES = 32  # sinusoidal features of the step / diffusion time


class ResidualNet(nn.Module):
    """MLP over concat(cond, flatten(base), flatten(x), time features) -> flatten(residual).

    The first layer is split by input: the (cond, base) part is computed once per sample by
    `embed_context` and reused by every pass of an iterative head, which is the same function as
    one Linear over the concatenation. The output layer starts at zero, so an untrained head
    predicts a zero residual and the policy starts from the plain decoded chunk.
    One `forward` call is one network pass (what `passes_per_sample` counts).
    """

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, hidden: int, layers: int,
                 with_input: bool, with_time: bool):
        super().__init__()
        if layers < 1:
            raise ValueError(f"head layers: expected >= 1, got {layers}")
        self.horizon, self.action_dim = horizon, action_dim
        flat = horizon * action_dim
        self.context_in = nn.Linear(cond_dim + flat, hidden)
        self.x_in = nn.Linear(flat, hidden, bias=False) if with_input else None
        self.time_in = nn.Linear(TIME_FEATURES, hidden, bias=False) if with_time else None
        if with_time:
            half = TIME_FEATURES // 2
            # t in [0, 1]: angular frequencies 1..1000 resolve 1000 diffusion steps
            self.register_buffer("freqs", torch.exp(torch.linspace(0.0, math.log(1000.0), half)), persistent=False)
        trunk: list[nn.Module] = [nn.SiLU()]
        for _ in range(layers - 1):
            trunk += [nn.Linear(hidden, hidden), nn.SiLU()]
        self.trunk = nn.Sequential(*trunk)
        self.out = nn.Linear(hidden, flat)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def embed_context(self, cond: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """First-layer pre-activation from (cond, base): (B, hidden)."""
        return self.context_in(torch.cat([cond, base.flatten(1)], dim=1))

    def forward(self, context: torch.Tensor, x: torch.Tensor | None = None,
                t: torch.Tensor | None = None) -> torch.Tensor:
        """One pass: context (B,hidden) from `embed_context`, x (B,H,d), t (B,) or (1,) -> (B,H,d)."""
        h = context
        if self.x_in is not None:
            h = h + self.x_in(x.flatten(1))
        if self.time_in is not None:
            angles = t.to(h.dtype)[:, None] * self.freqs
            h = h + self.time_in(torch.cat([angles.sin(), angles.cos()], dim=1))
        return self.out(self.trunk(h)).view(-1, self.horizon, self.action_dim)


class RefinementHead(nn.Module):
    """`loss(cond, base, residual)` to train, `sample(cond, base)` to refine; built from HeadConfig.

    `generator` makes the noise of a stochastic loss or sample reproducible (e.g. a validation loss
    that is comparable across epochs); without it the global RNG is used.
    """

    name: str = ""
    samples: bool = False  # True where `sample` draws noise (its output depends on the generator)

    @property
    def passes_per_sample(self) -> int:
        """Network evaluations one `sample` call makes."""
        raise NotImplementedError

    def loss(self, cond: torch.Tensor, base: torch.Tensor, residual: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    def sample(self, cond: torch.Tensor, base: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError


def gaussian_like(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)


def residual_error(kind: str):
    """The regression error a residual head trains with (HeadConfig.loss): mse or l1, as f(pred, target)."""
    return F.l1_loss if kind == "l1" else F.mse_loss
