"""Where the tensors live and in which precision: `--device auto|cpu|cuda`, `--precision auto|bf16|fp16|fp32`.

Precision "auto" picks what is fast on the hardware at hand, never what is emulated:
- CPU: bfloat16 autocast only where the CPU computes bfloat16 natively (AVX512-BF16 or AMX);
  elsewhere (e.g. AVX2-only) autocast emulates it and a Stage I step is ~6x slower than float32.
- CUDA: bfloat16 autocast where the card has it (Ampere and later), else float16 with a grad scaler.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import torch

from arpctl.config import PRECISIONS, check_device_name
from arpctl.util.errors import ArpctlError, UsageError

log = logging.getLogger("arpctl")

# /proc/cpuinfo flags of x86 CPUs that run bfloat16 matmuls in hardware
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def resolve_device(name: str, local_rank: int | None = None) -> torch.device:
    """auto -> cuda when there is one, else cpu; cuda without a GPU is a one-line error (exit 1).

    Under torchrun each rank takes the GPU of its local rank (cuda -> cuda:LOCAL_RANK).
    """
    check_device_name(name)
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        why = ("this torch is a CPU-only build" if not torch.backends.cuda.is_built()
               else "no CUDA device is visible (check nvidia-smi and CUDA_VISIBLE_DEVICES)")
        raise ArpctlError(f"--device {name}: CUDA is not available: {why}")
    if ":" in name:
        index = int(name.split(":")[1])
    else:
        index = local_rank or 0
    if index >= torch.cuda.device_count():
        raise ArpctlError(f"--device {name}: there are only {torch.cuda.device_count()} CUDA device(s)")
    torch.cuda.set_device(index)
    return torch.device("cuda", index)


@functools.lru_cache(maxsize=1)
def cpu_runs_bf16_natively(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True where the CPU has bfloat16 instructions (AVX512-BF16, AMX); unknown CPUs count as no."""
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            return any(flag in flags for flag in NATIVE_BF16_FLAGS)
    return False


@dataclass(frozen=True)
class Precision:
    name: str          # bf16 | fp16 | fp32 (resolved, never auto)
    device_type: str   # cpu | cuda
    reason: str = ""

    @property
    def dtype(self) -> torch.dtype | None:
        return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.name)

    def autocast(self):
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def grad_scaler(self) -> "torch.amp.GradScaler | None":
        """float16 gradients underflow without loss scaling; bfloat16 and float32 need none."""
        return torch.amp.GradScaler(self.device_type) if self.name == "fp16" else None


def resolve_precision(setting: str, device: torch.device) -> Precision:
    if setting not in PRECISIONS:
        raise UsageError(f"--precision: expected {', '.join(PRECISIONS)}, got {setting!r}")
    kind = device.type
    if kind == "cuda":
        has_bf16 = torch.cuda.is_bf16_supported()
        if setting == "auto":
            return (Precision("bf16", kind, "the GPU has bfloat16") if has_bf16 else
                    Precision("fp16", kind, "the GPU has no bfloat16: float16 with a grad scaler"))
        if setting == "bf16" and not has_bf16:
            raise ArpctlError(f"--precision bf16: {torch.cuda.get_device_name(device)} has no bfloat16 "
                              "(use --precision fp16 or auto)")
        return Precision(setting, kind, "asked for")
    if setting == "fp16":
        raise UsageError("--precision fp16 is for CUDA; on the CPU use bf16, fp32 or auto")
    if setting == "auto":
        return (Precision("bf16", kind, "the CPU has native bfloat16") if cpu_runs_bf16_natively() else
                Precision("fp32", kind, "the CPU has no native bfloat16, which autocast would emulate slowly"))
    return Precision(setting, kind, "asked for")


def pin(tensor: torch.Tensor, device: torch.device) -> torch.Tensor:
    """Page-locked host memory, so the copy to a GPU is one DMA that overlaps compute; a no-op for the CPU."""
    return tensor.pin_memory() if device.type == "cuda" else tensor


def to_device(batch: dict, device: torch.device) -> dict:
    """A batch dict (tensors, and dicts of tensors for images) on `device`; nothing is copied for the CPU."""
    if device.type == "cpu":
        return batch
    return {key: to_device(value, device) if isinstance(value, dict) else
            pin(value, device).to(device, non_blocking=True) for key, value in batch.items()}
