"""Data-parallel training over torchrun's processes: gloo on the CPU, NCCL on CUDA.

Each rank trains on its own slice of every global batch; after backward the gradients are
averaged with one all-reduce (what DistributedDataParallel does, without its forward hooks: the
loop calls the models' `loss` methods, not `forward`). Buffers that learn from data (the VQ
codebook EMA, the DDPM residual bound) follow rank 0 after every step, as DDP's broadcast_buffers.
Rank 0 alone writes the run folder; the others wait for it at barriers.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from arpctl.util.errors import ArpctlError, UsageError

# Rank 0 evaluates in the simulator between epochs while the others wait: give it time.
BARRIER_TIMEOUT = timedelta(hours=2)
MESSAGE_BYTES = 2048


@dataclass(frozen=True)
class Ranks:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def ranks_from_environment() -> Ranks:
    """What torchrun (or a Slurm launch through it) tells each process; one process otherwise."""
    try:
        return Ranks(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
                     int(os.environ.get("LOCAL_RANK", 0)))
    except ValueError as err:
        raise ArpctlError(f"RANK / WORLD_SIZE / LOCAL_RANK: expected integers from torchrun ({err})") from None


def init_process_group(ranks: Ranks, device: torch.device) -> None:
    if not ranks.active or dist.is_initialized():
        return
    backend = "nccl" if device.type == "cuda" else "gloo"
    kwargs = {"device_id": device} if backend == "nccl" else {}
    dist.init_process_group(backend, timeout=BARRIER_TIMEOUT, **kwargs)


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ranks: Ranks) -> None:
    if ranks.active:
        dist.barrier()


def on_main(ranks: Ranks, fn, device: torch.device):
    """Run `fn` on rank 0 only (it writes files); every rank raises rank 0's error, so none waits forever."""
    error: ArpctlError | None = None
    result = None
    if ranks.main:
        try:
            result = fn()
        except ArpctlError as err:
            error = err
    if ranks.active:
        error = _broadcast_error(error, device)
    if error is not None:
        raise error
    return result


def _broadcast_error(error: ArpctlError | None, device: torch.device) -> ArpctlError | None:
    buf = torch.zeros(MESSAGE_BYTES + 1, dtype=torch.uint8, device=device)
    if error is not None:
        text = str(error).encode()[:MESSAGE_BYTES]
        buf[0] = error.exit_code
        buf[1:1 + len(text)] = torch.tensor(list(text), dtype=torch.uint8)
    dist.broadcast(buf, 0)
    code = int(buf[0])
    if code == 0:
        return None
    text = bytes(buf[1:].cpu().tolist()).rstrip(b"\0").decode(errors="replace")
    return error or (UsageError(text) if code == UsageError.exit_code else ArpctlError(text))


def broadcast_parameters(module: torch.nn.Module) -> None:
    """Every rank starts from rank 0's weights and buffers."""
    _broadcast_from_main([p.data for p in module.parameters()] + list(module.buffers()))


def average_gradients(params: list[torch.nn.Parameter], world: int) -> None:
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def broadcast_buffers(module: torch.nn.Module) -> None:
    """Rank 0's buffers to every rank."""
    _broadcast_from_main(list(module.buffers()))


def _broadcast_from_main(tensors: list[torch.Tensor]) -> None:
    """One broadcast per dtype, in place (bool travels as uint8, which every backend carries)."""
    by_dtype: dict[torch.dtype, list[torch.Tensor]] = {}
    for t in tensors:
        by_dtype.setdefault(t.dtype, []).append(t)
    for dtype, group in by_dtype.items():
        flat = torch.cat([t.reshape(-1) for t in group])
        if dtype == torch.bool:
            flat = flat.to(torch.uint8)
        dist.broadcast(flat, 0)
        offset = 0
        for t in group:
            t.copy_(flat[offset:offset + t.numel()].view(t.shape).to(dtype))
            offset += t.numel()


def mean_over_ranks(values: dict[str, float], device: torch.device) -> dict[str, float]:
    """The ranks' means of the same keys (every rank logs the same keys: they run the same code)."""
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return dict(zip(keys, (t / dist.get_world_size()).tolist()))


def gather_rng_states(device: torch.device, state: torch.Tensor | None = None) -> list[torch.Tensor]:
    """Every rank's RNG state (default: torch's CPU one), in rank order; rank 0 saves them all."""
    state = (torch.get_rng_state() if state is None else state).to(device)
    parts = [torch.empty_like(state) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, state)
    return [p.cpu() for p in parts]


def torchrun_command(argv: list[str], nproc: int) -> list[str]:
    """`arpctl ARGV` as torchrun's workers on this machine (a free port, no rendezvous server)."""
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
            "-m", "arpctl", *argv]


def launch_torchrun(argv: list[str], nproc: int) -> int:
    """Run `arpctl ARGV` under torchrun with `nproc` workers; their exit status is ours."""
    env = dict(os.environ)
    # torchrun sets 1 thread per worker when unset; share the cores out instead
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // nproc)))
    return subprocess.run(torchrun_command(argv, nproc), env=env).returncode
