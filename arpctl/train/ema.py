"""An exponential moving average of a model's parameters, for Stage II to act with (`--policy-ema`).

Stage II trains at a learning rate of 1e-3 for a few thousand steps on ten demos, so the last
step's weights carry that step's batch noise; Diffusion Policy acts with such an average instead.
Measured here at 0.995 it helped neither ARP nor BC (CHANGELOG), so it is off by default. Early
steps get a shorter memory, so the average never drags the random initial weights along:
decay_t = min(decay, (1 + t) / (10 + t)).
"""

from __future__ import annotations

from contextlib import contextmanager

import torch


class WeightAverage:
    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must lie in (0, 1), got {decay}")
        self.decay = decay
        named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        self.names, self.params = [n for n, _ in named], [p for _, p in named]
        self.shadow = [p.detach().clone() for p in self.params]

    def decay_at(self, step: int) -> float:
        return min(self.decay, (1 + step) / (10 + step))

    @torch.no_grad()
    def update(self, step: int) -> None:
        """Fold in the weights after optimizer step `step` (counted from 0)."""
        torch._foreach_lerp_(self.shadow, [p.detach() for p in self.params], 1.0 - self.decay_at(step))

    @torch.no_grad()
    def _swap(self) -> None:
        for p, s in zip(self.params, self.shadow):
            live = p.detach().clone()
            p.copy_(s)
            s.copy_(live)

    @contextmanager
    def applied(self):
        """The model holds the averaged weights inside the block and its training weights again after."""
        self._swap()
        try:
            yield
        finally:
            self._swap()

    def apply_for_good(self) -> None:
        """Leave the averaged weights in the model (training is over)."""
        self._swap()

    def live_weights(self) -> dict[str, torch.Tensor]:
        """The training weights while `applied` is active (they sit in the shadow then), by parameter name."""
        return {n: s.detach().cpu().contiguous() for n, s in zip(self.names, self.shadow)}

    @torch.no_grad()
    def restore(self, live: dict[str, torch.Tensor]) -> None:
        """Resume: the model was loaded with the averaged weights; put them in the shadow and `live`
        (the training weights saved beside them) back into the model."""
        for n, p, s in zip(self.names, self.params, self.shadow):
            s.copy_(p.detach())
            p.copy_(live[n])
