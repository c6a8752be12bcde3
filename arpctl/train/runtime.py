"""Where and how a training process computes: its device, its precision, its rank among torchrun's."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from arpctl.config import RunConfig
from arpctl.train.devices import Precision, resolve_device, resolve_precision
from arpctl.train.distributed import Ranks, init_process_group, ranks_from_environment

log = logging.getLogger("arpctl")


@dataclass(frozen=True)
class Runtime:
    device: torch.device
    precision: Precision
    ranks: Ranks = Ranks()

    def describe(self) -> str:
        where = f"{self.device}" + (f", rank {self.ranks.rank} of {self.ranks.world}" if self.ranks.active else "")
        return f"{where}, {self.precision.name} ({self.precision.reason})"


def cpu_runtime() -> Runtime:
    """The default for callers that do not choose: one process on the CPU, precision auto."""
    return Runtime(torch.device("cpu"), resolve_precision("auto", torch.device("cpu")))


def resolve_runtime(cfg: RunConfig) -> Runtime:
    """The config's device and precision for this process; joins torchrun's process group when launched by it."""
    ranks = ranks_from_environment()
    device = resolve_device(cfg.train.device, ranks.local_rank if ranks.active else None)
    precision = resolve_precision(cfg.train.precision, device)
    init_process_group(ranks, device)
    if not ranks.main:
        log.setLevel(logging.WARNING)  # one rank speaks
    return Runtime(device, precision, ranks)
