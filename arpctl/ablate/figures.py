"""The paper's Fig. 5 for a core ablation: visual embeddings against pre-quantized action latents,
with and without Stage I alignment.

Both models are put through the same procedure, so the picture compares like with like: each
modality is reduced by PCA, a linear CCA is fitted on half of the samples, and the other half is
shown (t-SNE) and scored (paired / unpaired distance; about 1 = unrelated, lower = aligned).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from arpctl.util.fsutil import atomic_write_json

log = logging.getLogger("arpctl")

SAMPLES = 400
SHARED_DIM = 8


@torch.no_grad()
def cell_embeddings(run_dir: Path, samples: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """(visual (n, E), flattened pre-quantized action latents (n, N*D)) of a trained run."""
    from arpctl.data.reader import ChunkDataset
    from arpctl.models.policy import to_tensors
    from arpctl.train.run_folder import read_run_config
    from arpctl.train.loop import load_policy, load_tokenizer

    cfg, meta, _ = read_run_config(run_dir)
    ds = ChunkDataset(cfg.dataset, horizon=cfg.tokenizer.horizon, history=cfg.train.history)
    ids = np.linspace(0, len(ds) - 1, min(samples, len(ds))).astype(np.int64)
    batch = to_tensors(ds.batch(ids))
    skill = load_tokenizer(run_dir, cfg, meta)
    latent = skill.tokenizer.encode(skill.normalizer.actions(batch["actions"])).flatten(1)
    if skill.obs_encoder is not None:
        visual = skill.visual(batch)
    else:
        # without alignment Stage I has no vision encoder: take the policy's
        policy = load_policy(run_dir, cfg, meta)
        visual = policy.obs_encoder(batch["images"], policy.normalizer.states(batch["states"])).visual
    return visual.float().numpy(), latent.float().numpy()


def shared_space(visual: np.ndarray, latent: np.ndarray, dim: int = SHARED_DIM) -> tuple[np.ndarray, np.ndarray]:
    """Held-out CCA projections: fitted on the even rows, returned for the odd rows."""
    from sklearn.cross_decomposition import CCA
    from sklearn.decomposition import PCA

    fit, show = slice(0, None, 2), slice(1, None, 2)
    n_fit = len(visual[fit])
    reduced = []
    for x in (visual, latent):
        k = min(16, x.shape[1], n_fit - 1)
        reduced.append(PCA(n_components=k, random_state=0).fit(x[fit]).transform(x))
    k = min(dim, reduced[0].shape[1], reduced[1].shape[1])
    cca = CCA(n_components=k, max_iter=1000).fit(reduced[0][fit], reduced[1][fit])
    v, a = cca.transform(reduced[0][show], reduced[1][show])
    return v, a


def plot_core_tsne(root: Path, cells) -> dict[str, float] | None:
    from arpctl.ablate.cells import cell_finished
    from arpctl.train.curves import plot_alignment_tsne

    chosen = {}
    for label, variant in (("without alignment", "irh"), ("with alignment", "arp")):
        cell = next((c for c in cells if c.variant == variant and cell_finished(c)), None)
        if cell is None:
            log.warning("t-SNE: no finished %r cell yet; skipped", variant)
            return None
        chosen[label] = cell
    pairs = {label: shared_space(*cell_embeddings(cell.folder)) for label, cell in chosen.items()}
    ratios = plot_alignment_tsne(pairs, root / "tsne.png")
    atomic_write_json(root / "tsne.json", {"paired_over_unpaired_distance": ratios,
                                           "cells": {label: cell.id for label, cell in chosen.items()}})
    log.info("t-SNE: %s (paired/unpaired distance: %s)", root / "tsne.png",
             ", ".join(f"{k} {v:.3f}" for k, v in ratios.items()))
    return ratios
