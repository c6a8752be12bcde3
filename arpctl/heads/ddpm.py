"""DDPM head: denoising diffusion over the residual chunk, epsilon prediction given (cond, base, t).

Noise schedule: cosine (Nichol & Dhariwal 2021) over cfg.ddpm_train_steps, betas capped at 0.999
(as Diffusion Policy's "squaredcos_cap_v2"). Sampling with cfg.ddpm_infer_steps:
- equal to the train steps: DDPM ancestral sampling, one pass per train step;
- fewer: deterministic DDIM (eta = 0) over evenly strided timesteps from T-1 down to 0, one pass per
  strided step.
Both are written through the x0 estimate x0_hat = (x_t - sqrt(1 - ab_t) eps) / sqrt(ab_t), clamped
per action dim to the largest |residual| seen in training (a saved buffer): without the clamp the
strided sampler blew up (x0_hat divides by sqrt(ab_{T-1}) ~ 5e-4 at T = 100). The per-step
coefficients are fixed at construction (Python floats, computed in float64).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from arpctl.config import HeadConfig
from arpctl.util.errors import UsageError
from arpctl.heads.base import RefinementHead, ResidualNet, gaussian_like


def cosine_alpha_bars(steps: int, s: float = 0.008, max_beta: float = 0.999) -> list[float]:
    """Cumulative products of (1 - beta_t), t = 0..steps-1."""
    def f(t: float) -> float:
        return math.cos((t / steps + s) / (1 + s) * math.pi / 2) ** 2

    alpha_bars, running = [], 1.0
    for t in range(steps):
        beta = min(1.0 - f(t + 1) / f(t), max_beta)
        running *= 1.0 - beta
        alpha_bars.append(running)
    return alpha_bars


# (t, 1/sqrt(ab_t), sqrt(1-ab_t), c0, cx, ce, sigma): x_prev = c0*x0_hat + cx*x_t + ce*eps + sigma*z
Step = tuple[int, float, float, float, float, float, float]


class DDPMHead(RefinementHead):
    samples = True
    name = "ddpm"

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, cfg: HeadConfig):
        super().__init__()
        train_steps, infer_steps = cfg.ddpm_train_steps, cfg.ddpm_infer_steps
        if train_steps < 1:
            raise UsageError(f"head.ddpm_train_steps: expected >= 1, got {train_steps}")
        if not 1 <= infer_steps <= train_steps:
            raise UsageError(f"head.ddpm_infer_steps: expected 1..ddpm_train_steps ({train_steps}), "
                             f"got {infer_steps}")
        ab = cosine_alpha_bars(train_steps)
        self.register_buffer("sqrt_ab", torch.tensor([math.sqrt(a) for a in ab]), persistent=False)
        self.register_buffer("sqrt_1m_ab", torch.tensor([math.sqrt(1 - a) for a in ab]), persistent=False)
        # network time input: (t + 1) / T in (0, 1]
        self.register_buffer("time_inputs", (torch.arange(train_steps) + 1.0) / train_steps, persistent=False)
        # largest |residual| per action dim seen in training (0 = not trained yet: no clamp)
        self.register_buffer("residual_bound", torch.zeros(action_dim))
        self.ancestral = infer_steps == train_steps
        self.plan = self._ancestral_plan(ab) if self.ancestral else self._ddim_plan(ab, infer_steps)
        self.net = ResidualNet(cond_dim, horizon, action_dim, cfg.hidden, cfg.layers,
                               with_input=True, with_time=True)

    @staticmethod
    def _ancestral_plan(ab: list[float]) -> list[Step]:
        """DDPM posterior q(x_{t-1} | x_t, x0_hat): mean = c0 * x0_hat + cx * x_t, std sigma."""
        plan = []
        for t in reversed(range(len(ab))):
            prev = ab[t - 1] if t > 0 else 1.0
            beta = 1.0 - ab[t] / prev
            c0 = math.sqrt(prev) * beta / (1.0 - ab[t])
            cx = math.sqrt(1.0 - beta) * (1.0 - prev) / (1.0 - ab[t])
            sigma = math.sqrt(beta * (1.0 - prev) / (1.0 - ab[t]))
            plan.append((t, 1.0 / math.sqrt(ab[t]), math.sqrt(1.0 - ab[t]), c0, cx, 0.0, sigma))
        return plan

    @staticmethod
    def _ddim_plan(ab: list[float], steps: int) -> list[Step]:
        """DDIM eta = 0: x_prev = sqrt(ab_prev) * x0_hat + sqrt(1 - ab_prev) * eps."""
        last = len(ab) - 1
        times = [round(last - i * last / (steps - 1)) for i in range(steps)] if steps > 1 else [last]
        plan = []
        for j, t in enumerate(times):
            prev = ab[times[j + 1]] if j + 1 < len(times) else 1.0
            plan.append((t, 1.0 / math.sqrt(ab[t]), math.sqrt(1.0 - ab[t]),
                         math.sqrt(prev), 0.0, math.sqrt(1.0 - prev), 0.0))
        return plan

    @property
    def passes_per_sample(self) -> int:
        return len(self.plan)

    def loss(self, cond: torch.Tensor, base: torch.Tensor, residual: torch.Tensor,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        if self.training:
            with torch.no_grad():
                torch.maximum(self.residual_bound, residual.detach().abs().amax(dim=(0, 1)).float(),
                              out=self.residual_bound)
        eps = gaussian_like(residual, generator)
        t = torch.randint(0, len(self.sqrt_ab), (residual.shape[0],), generator=generator, device=residual.device)
        noisy = self.sqrt_ab[t, None, None] * residual + self.sqrt_1m_ab[t, None, None] * eps
        pred = self.net(self.net.embed_context(cond, base), noisy, self.time_inputs[t])
        mse = F.mse_loss(pred, eps)
        return mse, {"ddpm_eps_mse": mse.item()}

    def sample(self, cond: torch.Tensor, base: torch.Tensor,
               generator: torch.Generator | None = None) -> torch.Tensor:
        context = self.net.embed_context(cond, base)
        bound = torch.where(self.residual_bound > 0, self.residual_bound, torch.inf).to(base.dtype)
        x = gaussian_like(base, generator)
        for t, inv_sqrt_ab, sqrt_1m_ab, c0, cx, ce, sigma in self.plan:
            eps = self.net(context, x, self.time_inputs[t:t + 1])
            # Diffusion Policy's clip_sample, with the range taken from the training residuals
            x0 = torch.maximum(torch.minimum((x - sqrt_1m_ab * eps) * inv_sqrt_ab, bound), -bound)
            x_next = c0 * x0 + cx * x + ce * eps
            if sigma > 0:
                x_next = x_next + sigma * gaussian_like(x, generator)
            x = x_next
        return x
