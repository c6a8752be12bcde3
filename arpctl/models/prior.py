"""Stage II skill prior pi(z | C): a decoder-only transformer over [context] + [<s>] + [z_1..z_{N-1}].

Attention is causal over the whole sequence (context tokens included), so the hidden state at
<s> depends on the context only: it is the same in teacher-forced training and in generation, and
is the `cond` the refinement heads are conditioned on.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from arpctl.models.layers import Block, KVCache


def token_loss(logits: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Cross-entropy of logits (B,N,V) against tokens (B,N), and the token accuracy.

    Separate from `SkillPrior.loss` so that a caller who also needs `cond` runs `forward` once.
    """
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), tokens.reshape(-1))
    acc = (logits.argmax(-1) == tokens).float().mean().item()
    return ce, {"token_acc": acc}


def smoothed_code_targets(grid: torch.Tensor, tokens: torch.Tensor, width: float) -> torch.Tensor:
    """Target indices (B,N) -> probabilities (B,N,V): a Gaussian of `width` around each target code,
    distances measured on `grid` (V, D), the codes placed one neighbour step apart (neighbour_grid)."""
    squared = (grid[tokens].unsqueeze(-2) - grid).pow(2).sum(-1)
    return torch.softmax(-squared / (2 * width ** 2), dim=-1)


def smoothed_token_loss(logits: torch.Tensor, tokens: torch.Tensor, grid: torch.Tensor, width: float) -> torch.Tensor:
    """Cross-entropy of logits (B,N,V) against `smoothed_code_targets` around tokens (B,N)."""
    soft = smoothed_code_targets(grid, tokens, width)
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), soft.reshape(-1, soft.shape[-1]))


def expected_codes(logits: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Logits (B,N,V) -> each token's expected code (B,N,D) under softmax(logits); table (V, D)."""
    return torch.softmax(logits.float(), dim=-1) @ table


def sample_logits(logits: torch.Tensor, temperature: float, top_k: int | None,
                  generator: torch.Generator | None) -> torch.Tensor:
    """One token per row of logits (B,V): greedy at temperature 0, else top-k + temperature sampling.

    top_k None or 0 samples from the whole vocabulary.
    """
    if temperature == 0:
        return logits.argmax(-1)
    logits = logits.float() / temperature
    candidates = None
    if top_k and top_k < logits.shape[-1]:
        logits, candidates = torch.topk(logits, top_k, dim=-1)
    # inverse-CDF draw: one uniform per row; torch.multinomial drew an exponential per vocabulary
    # entry, ~0.1 ms per token at V = 1000 on CPU
    cdf = torch.softmax(logits, dim=-1).cumsum(-1)
    u = torch.rand(cdf.shape[0], 1, generator=generator, device=cdf.device) * cdf[:, -1:]
    choice = torch.searchsorted(cdf, u, right=True).clamp_(max=cdf.shape[-1] - 1)
    return (choice if candidates is None else candidates.gather(1, choice)).squeeze(1)


class SkillPrior(nn.Module):
    def __init__(self, vocab_size: int, num_tokens: int, dim: int, layers: int, heads: int,
                 context_len: int, dropout: float = 0.0):
        super().__init__()
        self.vocab_size, self.num_tokens, self.context_len = vocab_size, num_tokens, context_len
        self.token_emb = nn.Embedding(vocab_size, dim)
        self.start = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        # context + <s> + z_1..z_{N-1}
        self.pos = nn.Parameter(torch.randn(1, context_len + num_tokens, dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, heads, dropout) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self.out = nn.Linear(dim, vocab_size)
        nn.init.normal_(self.token_emb.weight, std=0.02)

    def _check_context(self, context: torch.Tensor) -> int:
        if context.dim() != 3 or context.shape[2] != self.start.shape[2]:
            raise ValueError(f"context: expected (B, Lc, {self.start.shape[2]}), got {tuple(context.shape)}")
        if context.shape[1] > self.context_len:
            raise ValueError(f"context: {context.shape[1]} tokens exceed context_len {self.context_len}")
        return context.shape[1]

    def _run(self, x: torch.Tensor, offset: int, cache: KVCache | None) -> torch.Tensor:
        """Final-norm hidden states of positions offset..offset+L-1 (earlier ones live in `cache`)."""
        x = x + self.pos[:, offset:offset + x.shape[1]]
        for i, block in enumerate(self.blocks):
            x = block(x, causal=True, cache=cache, layer_id=i)
        return self.norm(x)

    def _prefix(self, context: torch.Tensor) -> torch.Tensor:
        return torch.cat([context, self.start.expand(context.shape[0], -1, -1)], dim=1)

    def forward(self, context: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Teacher-forced logits (B,N,V) for z_1..z_N, and cond (B,dim) = hidden state at <s>."""
        lc = self._check_context(context)
        if tokens.dim() != 2 or tokens.shape[1] != self.num_tokens:
            raise ValueError(f"tokens: expected (B, {self.num_tokens}), got {tuple(tokens.shape)}")
        x = torch.cat([self._prefix(context), self.token_emb(tokens[:, :-1])], dim=1)
        h = self._run(x, 0, None)
        return self.out(h[:, lc:]), h[:, lc]

    def loss(self, context: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        logits, _ = self(context, tokens)
        return token_loss(logits, tokens)

    @torch.no_grad()
    def generate(self, context: torch.Tensor, temperature: float = 1.0, top_k: int | None = None,
                 generator: torch.Generator | None = None, use_cache: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample tokens (B,N) autoregressively; also returns cond (B,dim).

        With `use_cache` the prefix runs once and each further token is one incremental position;
        without it the whole sequence is re-run for every token (kept to check the cache against).
        Call in eval mode: with dropout active the two paths draw different masks.
        """
        tokens, cond, _ = self.generate_with_logits(context, temperature, top_k, generator, use_cache)
        return tokens, cond

    @torch.no_grad()
    def generate_with_logits(self, context: torch.Tensor, temperature: float = 1.0, top_k: int | None = None,
                             generator: torch.Generator | None = None, use_cache: bool = True
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`generate`, plus the logits (B,N,V) each token was drawn from (for expected-code decoding)."""
        lc = self._check_context(context)
        prefix = self._prefix(context)
        cache = KVCache() if use_cache else None
        h = self._run(prefix, 0, cache)
        cond = h[:, -1]
        tokens = torch.empty(context.shape[0], self.num_tokens, dtype=torch.long, device=context.device)
        logits = [self.out(cond).float()]
        tokens[:, 0] = sample_logits(logits[0], temperature, top_k, generator)
        for i in range(1, self.num_tokens):
            if use_cache:
                step = self.token_emb(tokens[:, i - 1:i])
                last = self._run(step, lc + i, cache)[:, -1]
            else:
                x = torch.cat([prefix, self.token_emb(tokens[:, :i])], dim=1)
                last = self._run(x, 0, None)[:, -1]
            logits.append(self.out(last).float())
            tokens[:, i] = sample_logits(logits[-1], temperature, top_k, generator)
        return tokens, cond, torch.stack(logits, dim=1)
