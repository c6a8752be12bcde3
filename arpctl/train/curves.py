"""Pictures: training curves of one or more runs, and the t-SNE of aligned embeddings (paper Fig. 5).

matplotlib and scikit-learn are imported inside the functions (the CLI stays fast); figures are
drawn on an Agg canvas without pyplot, so no global backend is touched. A PNG is a derived picture
(training redraws curves.png as it resumes): it is replaced atomically, never left half-written;
a command that takes a user's output path checks --force (fsutil.check_output_free) itself.
"""

from __future__ import annotations

import io
import json
import logging
import math
from collections import defaultdict
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.fsutil import atomic_write_bytes

log = logging.getLogger("arpctl")

# Record fields that are the x axis or bookkeeping, not curves.
_NOT_CURVES = {"stage", "epoch", "step", "time_s"}
SUCCESS_PANEL = "eval: success_rate"

# (stage, key) -> epoch -> values seen at that epoch
Curves = dict[tuple[str, str], dict[int, list[float]]]


def read_jsonl(path: Path) -> list[dict]:
    """The JSON objects of a .jsonl file; malformed lines are skipped with a warning."""
    records = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as err:
            log.warning("%s:%d: skipped, not valid JSON (%s)", path, lineno, err.msg)
            continue
        epoch = obj.get("epoch") if isinstance(obj, dict) else None
        if isinstance(epoch, bool) or not isinstance(epoch, (int, float)) or not math.isfinite(epoch):
            log.warning("%s:%d: skipped, expected a JSON object with a numeric \"epoch\"", path, lineno)
            continue
        records.append(obj)
    return records


def run_curves(run_dir: str | Path, keys: Sequence[str] | None = None) -> Curves:
    """Every numeric metric of a run's metrics.jsonl per stage, and eval.jsonl's success rate.

    Several records at one epoch (per-step logging) are averaged into one point.
    """
    run_dir = Path(run_dir)
    curves: Curves = defaultdict(lambda: defaultdict(list))
    metrics, evals = run_dir / "metrics.jsonl", run_dir / "eval.jsonl"
    for rec in read_jsonl(metrics) if metrics.is_file() else []:
        stage = str(rec.get("stage", "train"))
        for key, value in rec.items():
            if key in _NOT_CURVES or (keys is not None and key not in keys) or not _is_number(value):
                continue
            curves[stage, key][int(rec["epoch"])].append(float(value))
    for rec in read_jsonl(evals) if evals.is_file() and (keys is None or "success_rate" in keys) else []:
        if _is_number(rec.get("success_rate")):
            curves["eval", "success_rate"][int(rec["epoch"])].append(float(rec["success_rate"]))
    return curves


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def plot_training_curves(runs: Mapping[str, str | Path] | str | Path, out_png: str | Path,
                         keys: Sequence[str] | None = None) -> list[str]:
    """A small-multiples grid, one panel per (stage, metric), one line per run; returns the panel titles.

    `runs` is {label: run folder} or one run folder (its curves.png). A run without metrics is
    skipped with a warning; no metrics at all is an error.
    """
    from matplotlib.ticker import MaxNLocator

    if isinstance(runs, (str, Path)):
        runs = {Path(runs).name: runs}
    per_run: dict[str, Curves] = {}
    for label, run_dir in runs.items():
        curves = run_curves(run_dir, keys)
        if curves:
            per_run[label] = curves
        else:
            log.warning("%s: no metrics.jsonl or eval.jsonl records, run %r skipped", run_dir, label)
    if not per_run:
        raise ArpctlError(f"no training metrics to plot in {', '.join(str(p) for p in runs.values())}")

    panels = sorted({p for curves in per_run.values() for p in curves}, key=_panel_order)
    fig, axes = _grid(len(panels))
    titles = []
    for ax, (stage, key) in zip(axes, panels):
        title = SUCCESS_PANEL if stage == "eval" else f"{stage}: {key}"
        titles.append(title)
        for label, curves in per_run.items():
            points = curves.get((stage, key))
            if points:
                epochs = sorted(points)
                ax.plot(epochs, [sum(points[e]) / len(points[e]) for e in epochs],
                        marker="o" if len(epochs) < 3 else None, markersize=3, linewidth=1.2, label=label)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("epoch", fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    top = None
    if len(per_run) > 1:
        ncol = min(len(per_run), 4)
        handles = {h.get_label(): h for ax in axes for h in ax.lines}  # every run, even one absent from panel 1
        fig.legend(list(handles.values()), list(handles), loc="upper center", ncol=ncol, fontsize=8, frameon=False)
        legend_inches = 0.1 + 0.2 * math.ceil(len(handles) / ncol)
        top = 1 - legend_inches / fig.get_figheight()
    _save(fig, out_png, top=top)
    return titles


def _panel_order(panel: tuple[str, str]) -> tuple:
    stage, key = panel
    # Stage I before Stage II, evaluation last; train/ before val/ within a stage.
    rank = {"tokenizer": 0, "policy": 1, "eval": 3}.get(stage, 2)
    return rank, stage, key.split("/", 1)[-1], key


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
    fig, axes = _grid(len(pairs), ncols_max=len(pairs), panel=(4.5, 4.2))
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
    _save(fig, out_png)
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


def _grid(n: int, ncols_max: int = 4, panel: tuple[float, float] = (3.6, 2.6)):
    from matplotlib.figure import Figure

    ncols = max(1, min(ncols_max, n))
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(panel[0] * ncols, panel[1] * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel().tolist()
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes[:n]


def _save(fig, out_png: str | Path, top: float | None = None) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.tight_layout(rect=(0, 0, 1, top) if top else None)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(out_png, buf.getvalue())
