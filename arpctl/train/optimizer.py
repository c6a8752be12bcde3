"""The optimiser both stages train with: AdamW, fused where torch has a fused kernel for the device."""

from __future__ import annotations

import torch

# torch's fused AdamW updates every parameter in one kernel; the default (foreach) runs a dozen ops
# over the parameter list: at the CPU defaults an optimiser step took 3.3 ms instead of 11.8 (Stage I)
# and 2.5 instead of 8.8 (Stage II; benchmarks/step_speed.py). The same update, to the last bits.
FUSED_DEVICES = ("cpu", "cuda")


def adamw(params, lr: float, weight_decay: float, device: torch.device) -> torch.optim.AdamW:
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay,
                             fused=True if device.type in FUSED_DEVICES else None)
