"""Training schedules: the refinement-loss warm-up lambda(n) and the learning-rate curve."""

from __future__ import annotations

import math

from arpctl.util.errors import UsageError


def refine_weight(epoch: float, k: float, t0: float) -> float:
    """The paper's lambda(n) = 1 / (1 + exp(-k (n - t0))), n = epoch.

    Written in the form that never overflows `exp` for large |k (n - t0)|.
    """
    z = k * (epoch - t0)
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


def cosine_lr(step: int, total: int, base_lr: float, min_lr: float, warmup: int = 0) -> float:
    """Linear warm-up over `warmup` steps, then cosine from `base_lr` to `min_lr` at `total`.

    Warm-up starts at base_lr / warmup (not 0) so that step 0 already moves the weights; steps past
    `total` stay at `min_lr`.
    """
    if total <= 0:
        raise UsageError(f"cosine_lr: total steps must be > 0, got {total}")
    if not 0 <= warmup <= total:
        raise UsageError(f"cosine_lr: warmup must be in [0, total={total}], got {warmup}")
    if step < warmup:
        return base_lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_lr + 0.5 * (base_lr - min_lr) * (1.0 + math.cos(math.pi * progress))
