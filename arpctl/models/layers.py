"""Transformer building blocks shared by the tokenizer and the prior.

Attention is written out (scores, softmax, weighted sum): for the short sequences here (8 tokens,
32 queries) it is several times faster on a CPU than `F.scaled_dot_product_attention`, whose
flash kernel's backward pass cost 48% of a Stage I step. Dropout masks are only drawn when
dropout > 0 and the module is training: generating them cost QueST 44% of its Stage I CPU time.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def sinusoidal_positions(length: int, dim: int) -> torch.Tensor:
    """(length, dim) fixed sinusoidal position table."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return table


class _MishFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        x = x.contiguous()
        ctx.save_for_backward(x)
        return F.mish(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return torch.ops.aten.mish_backward(grad.contiguous(), x)


class Mish(nn.Module):
    """nn.Mish, with its backward given a contiguous gradient.

    Where Mish sits between two transposes (the tokenizer's per-step LayerNorm inside a Conv1d stack)
    its gradient arrives transposed, and torch's CPU mish backward on mixed strides is a scalar loop:
    8x slower in bfloat16 at the tokenizer's sizes, about 5% of a Stage I step. Same forward; the
    backward is the same formula on the vectorised path (last-bit differences)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (torch.is_grad_enabled() and x.requires_grad):
            return F.mish(x)  # no backward to fix (Stage II's frozen tokenizer, inference)
        return _MishFunction.apply(x)


class KVCache:
    """Keys and values of past positions, one entry per attention layer."""

    def __init__(self) -> None:
        self.layers: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def append(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if layer in self.layers:
            pk, pv = self.layers[layer]
            k, v = torch.cat([pk, k], dim=2), torch.cat([pv, v], dim=2)
        self.layers[layer] = (k, v)
        return k, v

    def length(self, layer: int = 0) -> int:
        entry = self.layers.get(layer)
        return 0 if entry is None else entry[0].shape[2]


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, causal: bool = False,
                cache: KVCache | None = None, layer_id: int = 0) -> torch.Tensor:
        """Self-attention (context None) or cross-attention; `cache` extends keys/values (self only)."""
        source = x if context is None else context
        q = self._split(self.q(x))
        k, v = self.kv(source).chunk(2, dim=-1)
        k, v = self._split(k), self._split(v)
        mask = None
        if cache is not None:
            past = cache.length(layer_id)
            k, v = cache.append(layer_id, k, v)
            if causal and x.shape[1] > 1:
                # new queries sit at positions past..past+n-1 and see everything up to themselves
                n, total = x.shape[1], k.shape[2]
                mask = torch.ones(n, total, dtype=torch.bool, device=x.device).tril(diagonal=past)
            causal = False
        if causal and mask is None:
            mask = torch.ones(q.shape[2], k.shape[2], dtype=torch.bool, device=x.device).tril()
        scores = (q @ k.transpose(-2, -1)) * (q.shape[-1] ** -0.5)
        if mask is not None:
            scores = scores.masked_fill(~mask, float("-inf"))
        weights = scores.softmax(dim=-1)
        if self.dropout > 0 and self.training:
            weights = F.dropout(weights, self.dropout)
        y = weights @ v
        b, h, n, dh = y.shape
        return self.out(y.transpose(1, 2).reshape(b, n, h * dh))


class Block(nn.Module):
    """Pre-norm transformer block: self-attention, optional cross-attention, MLP."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, cross: bool = False, mlp_ratio: int = 4):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.cross = Attention(dim, heads, dropout) if cross else None
        self.norm_cross = nn.LayerNorm(dim) if cross else None
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, causal: bool = False,
                cache: KVCache | None = None, layer_id: int = 0) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm1(x), causal=causal, cache=cache, layer_id=layer_id))
        if self.cross is not None:
            x = x + self.drop(self.cross(self.norm_cross(x), context=context))
        return x + self.drop(self.mlp(self.norm2(x)))
