"""The paper's Fig. 5 for a core ablation: visual embeddings against pre-quantized action latents,
with and without Stage I alignment, drawn as a joint t-SNE.

Both models are put through the same procedure, so the picture compares like with like: each
modality is reduced by PCA, a linear CCA is fitted on half of the samples, and the other half is
shown (t-SNE) and scored (paired / unpaired distance; about 1 = unrelated, lower = aligned).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Mapping

import numpy as np

from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.fsutil import atomic_write_json
from arpctl.util.plotting import grid, save_png

log = logging.getLogger("arpctl")

SAMPLES = 400
SHARED_DIM = 8


def cell_embeddings(run_dir: Path, samples: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """(visual (n, E), flattened pre-quantized action latents (n, N*D)) of a trained run."""
    import torch

    from arpctl.data.reader import ChunkDataset
    from arpctl.models.policy import to_tensors
    from arpctl.train.run_folder import load_policy, load_tokenizer, read_run_config

    with torch.no_grad():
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


def plot_alignment_tsne(pairs: Mapping[str, tuple[np.ndarray, np.ndarray]], out_png: str | Path,
                        seed: int = 0) -> dict[str, float]:
    """Paper Fig. 5: per label, a joint t-SNE of paired visual embeddings and action latents.

    `pairs[label] = (visual (n, d), action_latent (n, d))`, row i of both from the same sample,
    already projected to a common d. Both are L2-normalised (the alignment compares cosines),
    t-SNE'd together (perplexity min(30, n/4), fixed seed), coloured by modality, with a thin
    line joining each pair. Returns per label the pairing ratio, measured on the normalised
    vectors, not in t-SNE space: mean distance between paired points / mean distance between
    unpaired points (i != j). About 1 when the modalities are unrelated; lower is better aligned.
    """
    from matplotlib.collections import LineCollection
    from sklearn.manifold import TSNE

    if not pairs:
        raise UsageError("t-SNE: expected at least one (visual, action latent) pair set")
    fig, axes = grid(len(pairs), ncols_max=len(pairs), panel=(4.5, 4.2))
    ratios = {}
    for ax, (label, (visual, latent)) in zip(axes, pairs.items()):
        visual, latent = _normalised_pair(label, visual, latent)
        ratios[label] = pairing_ratio(visual, latent)
        n = len(visual)
        tsne = TSNE(n_components=2, perplexity=min(30.0, n / 4), init="pca", random_state=seed)
        xy = tsne.fit_transform(np.concatenate([visual, latent]).astype(np.float64))
        vis_xy, act_xy = xy[:n], xy[n:]
        ax.add_collection(LineCollection(np.stack([vis_xy, act_xy], axis=1), colors="0.6",
                                         linewidths=0.3, alpha=0.5, zorder=1))
        ax.scatter(*vis_xy.T, s=8, c="tab:blue", label="visual embedding", zorder=2)
        ax.scatter(*act_xy.T, s=8, c="tab:orange", label="action latent", zorder=2)
        ax.set_title(f"{label}\npaired/unpaired distance {ratios[label]:.3f}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0].legend(fontsize=8, loc="best")
    save_png(fig, out_png)
    return ratios


def _normalised_pair(label: str, visual, latent) -> tuple[np.ndarray, np.ndarray]:
    visual, latent = np.asarray(visual, dtype=np.float64), np.asarray(latent, dtype=np.float64)
    if visual.ndim != 2 or visual.shape != latent.shape:
        raise UsageError(f"t-SNE {label!r}: expected visual and action latents of one shape (n, d), "
                         f"got {visual.shape} and {latent.shape}")
    if len(visual) < 4:
        raise UsageError(f"t-SNE {label!r}: expected at least 4 pairs, got {len(visual)}")
    if not (np.isfinite(visual).all() and np.isfinite(latent).all()):
        raise ArpctlError(f"t-SNE {label!r}: embeddings contain NaN or inf")
    eps = 1e-12  # a zero vector stays zero instead of becoming NaN
    return (visual / (np.linalg.norm(visual, axis=1, keepdims=True) + eps),
            latent / (np.linalg.norm(latent, axis=1, keepdims=True) + eps))


def pairing_ratio(visual: np.ndarray, latent: np.ndarray) -> float:
    """Mean paired distance / mean unpaired distance between rows of two (n, d) arrays."""
    sq = (visual ** 2).sum(1)[:, None] + (latent ** 2).sum(1)[None, :] - 2 * visual @ latent.T
    dist = np.sqrt(np.clip(sq, 0.0, None))
    n = len(dist)
    paired = np.trace(dist) / n
    unpaired = (dist.sum() - np.trace(dist)) / (n * (n - 1))
    return float(paired / unpaired) if unpaired > 0 else float("nan")


def plot_core_tsne(root: Path, cells) -> dict[str, float] | None:
    from arpctl.ablate.cells import cell_finished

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
