"""Flow-matching head: rectified flow from N(0, I) noise (t = 0) to the residual (t = 1).

Training: x_t = (1 - t) * noise + t * da with t ~ U(0, 1); the network predicts the velocity
da - noise. Sampling: cfg.flow_steps Euler steps of size 1/steps from t = 0, one pass each.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from arpctl.config import HeadConfig
from arpctl.util.errors import UsageError
from arpctl.heads.base import RefinementHead, ResidualNet, gaussian_like


class FlowHead(RefinementHead):
    samples = True
    name = "flow"

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, cfg: HeadConfig):
        super().__init__()
        if cfg.flow_steps < 1:
            raise UsageError(f"head.flow_steps: expected >= 1, got {cfg.flow_steps}")
        self.steps = cfg.flow_steps
        self.register_buffer("euler_times", torch.arange(self.steps) / self.steps, persistent=False)
        self.net = ResidualNet(cond_dim, horizon, action_dim, cfg.hidden, cfg.layers,
                               with_input=True, with_time=True)

    @property
    def passes_per_sample(self) -> int:
        return self.steps

    def loss(self, cond: torch.Tensor, base: torch.Tensor, residual: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        noise = gaussian_like(residual, generator)
        t = torch.rand(residual.shape[0], generator=generator, device=residual.device, dtype=residual.dtype)
        x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * residual
        pred = self.net(self.net.embed_context(cond, base), x_t, t)
        mse = F.mse_loss(pred, residual - noise)
        return mse, {"flow_velocity_mse": mse.item()}

    def sample(self, cond: torch.Tensor, base: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        context = self.net.embed_context(cond, base)
        x = gaussian_like(base, generator)
        dt = 1.0 / self.steps
        for i in range(self.steps):
            x = x + dt * self.net(context, x, self.euler_times[i:i + 1])
        return x
