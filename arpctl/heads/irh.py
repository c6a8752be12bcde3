"""Iterative Residual Head R(x, rho, C): ARP's Algorithm 1, generalised from 2 to k steps.

Step times rho_i = rho_fix * i / (k - 1), i = 0..k-1 (k = 1: the single time 0, which is the plain
MLP regression R(0, 0, C); k = 2: 0 and rho_fix, Algorithm 1 exactly).

Training, with one eps ~ N(0, I) per sample shared by every step (all steps lie on one noise path):
  x_0 = 0,  x_i = da + (1 - rho_i) * sigma * eps  (i > 0)
  loss = sum_i w_i * mean ||R(x_i, rho_i, C) - da||^2   (head.loss l1: the mean absolute error)
Inference, exactly k deterministic passes: d_0 = R(0, 0, C), d_i = R(d_{i-1}, rho_i, C).

Step weights: "uniform" w_i = 1/k. "mip" follows MIP (t* = rho_fix): for k = 2, w_0 = 1/t*^2 and
w_1 = 1/(1 - t*)^2, normalised to sum 1. Those are the inverse squared lengths of the time
intervals the two steps span ([0, t*] and [t*, 1]): the squared error of a step, read as a
velocity over its interval, scales that way. For k steps the same rule gives
w_i = 1 / (rho_{i+1} - rho_i)^2 with rho_k = 1, normalised.
"""

from __future__ import annotations

import torch

from arpctl.config import HeadConfig
from arpctl.util.errors import UsageError
from arpctl.heads.base import RefinementHead, ResidualNet, gaussian_like, residual_error


def irh_times(steps: int, rho_fix: float) -> list[float]:
    if steps < 1:
        raise UsageError(f"head.irh_steps: expected >= 1, got {steps}")
    if steps == 1:
        return [0.0]
    return [rho_fix * i / (steps - 1) for i in range(steps)]


def irh_step_weights(times: list[float], scheme: str) -> list[float]:
    if scheme == "uniform":
        return [1.0 / len(times)] * len(times)
    if scheme != "mip":
        raise UsageError(f"head.step_weights: expected uniform or mip, got {scheme!r}")
    ends = times[1:] + [1.0]
    spans = [end - start for start, end in zip(times, ends)]
    if min(spans) <= 0:
        raise UsageError(f"head.step_weights mip: step times {times} must increase and stay below 1 "
                         f"(rho_fix must be > 0 with more than one step)")
    raw = [1.0 / span ** 2 for span in spans]
    return [w / sum(raw) for w in raw]


class IterativeResidualHead(RefinementHead):
    name = "irh"

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, cfg: HeadConfig):
        super().__init__()
        times = irh_times(cfg.irh_steps, cfg.rho_fix)
        self.weights = irh_step_weights(times, cfg.step_weights)
        self.noise_scales = [(1.0 - rho) * cfg.sigma for rho in times]
        self.register_buffer("times", torch.tensor(times), persistent=False)
        self.loss_name = cfg.loss
        self.error = residual_error(cfg.loss)
        self.net = ResidualNet(cond_dim, horizon, action_dim, cfg.hidden, cfg.layers,
                               with_input=True, with_time=True)

    @property
    def passes_per_sample(self) -> int:
        return len(self.weights)

    def loss(self, cond: torch.Tensor, base: torch.Tensor, residual: torch.Tensor,
             generator: torch.Generator | None = None, noise: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """`noise` replaces the drawn eps (B,H,d), so a test can check the formula by hand."""
        eps = gaussian_like(residual, generator) if noise is None else noise
        context = self.net.embed_context(cond, base)
        total = residual.new_zeros(())
        logs: dict[str, float] = {}
        for i, (weight, scale) in enumerate(zip(self.weights, self.noise_scales)):
            x = torch.zeros_like(residual) if i == 0 else residual + scale * eps
            error = self.error(self.net(context, x, self.times[i:i + 1]), residual)
            total = total + weight * error
            logs[f"irh_{self.loss_name}_step{i}"] = error.item()
        return total, logs

    def sample(self, cond: torch.Tensor, base: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        context = self.net.embed_context(cond, base)
        estimate = torch.zeros_like(base)
        for i in range(len(self.weights)):
            estimate = self.net(context, estimate, self.times[i:i + 1])
        return estimate
