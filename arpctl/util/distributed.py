"""What a loss needs to know when its batch is one rank's shard of a data-parallel step.

Inside `sharded_batch()` (the training loop enters it for each step of a multi-rank run) a loss
that depends on the whole batch sees the whole batch: InfoNCE gathers every rank's embeddings as
negatives, and a masked mean divides by the mean count over ranks. Averaging the ranks' gradients
then gives exactly the gradient of the one-process loss on the global batch. Outside it (one
process, validation, inference) both are identities, so the CPU path never communicates.
"""

from __future__ import annotations

import contextlib

import torch
import torch.distributed as dist

_sharded = False


@contextlib.contextmanager
def sharded_batch(active: bool = True):
    global _sharded
    previous, _sharded = _sharded, active and dist.is_available() and dist.is_initialized() \
        and dist.get_world_size() > 1
    try:
        yield
    finally:
        _sharded = previous


class _GatherShards(torch.autograd.Function):
    """all_gather along dim 0 with a gradient: each rank gets back the summed gradient of its slice."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.rank, ctx.rows = dist.get_rank(), x.shape[0]
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        grad = grad.contiguous()
        dist.all_reduce(grad)  # gloo has no reduce_scatter; the slices are small
        return grad[ctx.rank * ctx.rows:(ctx.rank + 1) * ctx.rows]


def gather_shards(x: torch.Tensor) -> torch.Tensor:
    """(b, ...) of this rank -> (world * b, ...) of every rank, in rank order; x itself outside a shard."""
    return _GatherShards.apply(x) if _sharded else x


def mean_over_shards(count: torch.Tensor) -> torch.Tensor:
    """A count over this rank's shard -> its mean over the ranks (no gradient); the count itself outside."""
    if not _sharded:
        return count
    total = count.detach().clone()
    dist.all_reduce(total)
    return total / dist.get_world_size()
