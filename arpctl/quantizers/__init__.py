"""Quantizers behind one interface (base.Quantizer); REGISTRY maps --quantizer names to builders."""

from __future__ import annotations

from typing import Callable

from arpctl.config import TokenizerConfig
from arpctl.util.errors import UsageError
from arpctl.quantizers.base import Quantizer, QuantizerOutput, codebook_usage
from arpctl.quantizers.fsq import FSQ
from arpctl.quantizers.lfq import LFQ
from arpctl.quantizers.vq import VQ

QUANTIZERS: dict[str, Callable[[TokenizerConfig], Quantizer]] = {
    "fsq": lambda cfg: FSQ(cfg.fsq_levels),
    "vq": lambda cfg: VQ(cfg.vq_codebook_size, cfg.vq_dim, decay=cfg.vq_decay, commitment=cfg.vq_commitment),
    "lfq": lambda cfg: LFQ(cfg.lfq_bits, entropy_weight=cfg.lfq_entropy_weight,
                           inv_temperature=cfg.lfq_inv_temperature),
}
REGISTRY = QUANTIZERS


def build_quantizer(cfg: TokenizerConfig) -> Quantizer:
    if cfg.quantizer not in QUANTIZERS:
        raise UsageError(f"--quantizer: expected one of {', '.join(QUANTIZERS)}, got {cfg.quantizer!r}")
    return QUANTIZERS[cfg.quantizer](cfg)


__all__ = ["FSQ", "LFQ", "QUANTIZERS", "REGISTRY", "VQ", "Quantizer", "QuantizerOutput",
           "build_quantizer", "codebook_usage"]
