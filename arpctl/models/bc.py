"""The plain behaviour-cloning baseline: the same observation encoder, a chunk of actions regressed directly.

Context = [task token] + the observation tokens (the very ones ARP's prior reads), then a readout
token; a small bidirectional transformer of the prior's size summarises them, and an MLP of the
refinement head's size maps the readout to H actions. L1 on normalised actions (as ACT).
No tokenizer, no prior, no refinement: what ARP adds is measured against this.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from arpctl.config import RunConfig
from arpctl.data.meta import DatasetMeta
from arpctl.models.layers import Block
from arpctl.models.policy import Normalizer, executed_l1, masked_l1, observation_encoder


class BCPolicy(nn.Module):
    samples_actions = False  # one regression, no random draws when acting

    def __init__(self, cfg: RunConfig, meta: DatasetMeta):
        super().__init__()
        self.cfg, self.meta = cfg, meta
        self.normalizer = Normalizer(meta)
        self.obs_encoder = observation_encoder(cfg, meta)
        dim = cfg.prior.dim
        self.horizon, self.action_dim = cfg.tokenizer.horizon, meta.action_dim
        self.task_embedding = nn.Embedding(max(len(meta.tasks), 1), dim)
        self.readout = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.pos = nn.Parameter(torch.randn(1, 2 + self.obs_encoder.n_ctx, dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, cfg.prior.heads, cfg.prior.bc_dropout)
                                    for _ in range(cfg.prior.layers))
        self.norm = nn.LayerNorm(dim)
        layers: list[nn.Module] = []
        width = dim
        for _ in range(max(cfg.head.layers - 1, 0)):
            layers += [nn.Linear(width, cfg.head.hidden), nn.SiLU()]
            width = cfg.head.hidden
        self.mlp = nn.Sequential(*layers, nn.Linear(width, self.horizon * self.action_dim))

    def forward(self, batch: dict) -> torch.Tensor:
        """Normalised action chunk (B, H, d_a)."""
        obs = self.obs_encoder(batch["images"], self.normalizer.states(batch["states"])).tokens
        task = self.task_embedding(batch["task_index"]).unsqueeze(1)
        x = torch.cat([task, obs.to(task.dtype), self.readout.expand(obs.shape[0], -1, -1)], dim=1) + self.pos
        for block in self.blocks:
            x = block(x)
        out = self.mlp(self.norm(x[:, -1]))
        return out.float().view(-1, self.horizon, self.action_dim)

    def loss(self, batch: dict, refine_weight: float = 1.0) -> tuple[torch.Tensor, dict]:
        """L1 on the chunk; `refine_weight` (ARP's lambda(n)) is accepted for the shared loop and unused."""
        actions = self.normalizer.actions(batch["actions"])
        l1 = masked_l1(self(batch), actions, batch["action_is_pad"])
        return l1, {"action_l1": l1.item()}

    @torch.inference_mode()
    def predict(self, batch: dict, generator: torch.Generator | None = None, greedy: bool = False) -> dict:
        return {"refined": self(batch)}

    @torch.inference_mode()
    def act(self, batch: dict, generator: torch.Generator | None = None) -> np.ndarray:
        return self.normalizer.unnormalize_actions(self(batch)).cpu().numpy()

    @torch.no_grad()
    def evaluate(self, batch: dict) -> dict:
        actions = self.normalizer.actions(batch["actions"])
        pred, is_pad = self(batch), batch["action_is_pad"]
        return {"refined_l1": masked_l1(pred, actions, is_pad).item(),
                "executed_l1": executed_l1(pred, actions, is_pad, self.cfg.train.execute_steps)}
