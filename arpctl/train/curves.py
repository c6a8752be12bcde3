"""Training curves of one or more runs: RUN/curves.png after training, ABLATION/curves.png with --plot.

matplotlib is imported inside the functions (the CLI stays fast); see util/plotting.py for how
figures are drawn and saved.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from pathlib import Path
from typing import Mapping, Sequence

from arpctl.util.errors import ArpctlError
from arpctl.util.jsonl import read_jsonl
from arpctl.util.plotting import grid, save_png

log = logging.getLogger("arpctl")

# Record fields that are the x axis or bookkeeping, not curves.
_NOT_CURVES = {"stage", "epoch", "step", "time_s"}
SUCCESS_PANEL = "eval: success_rate"

# (stage, key) -> epoch -> values seen at that epoch
Curves = dict[tuple[str, str], dict[int, list[float]]]


def run_curves(run_dir: str | Path, keys: Sequence[str] | None = None) -> Curves:
    """Every numeric metric of a run's metrics.jsonl per stage, and eval.jsonl's success rate.

    Several records at one epoch (per-step logging) are averaged into one point.
    """
    run_dir = Path(run_dir)
    curves: Curves = defaultdict(lambda: defaultdict(list))
    metrics, evals = run_dir / "metrics.jsonl", run_dir / "eval.jsonl"
    for rec in read_jsonl(metrics, bad_lines="warn", require_number="epoch"):
        stage = str(rec.get("stage", "train"))
        for key, value in rec.items():
            if key in _NOT_CURVES or (keys is not None and key not in keys) or not _is_number(value):
                continue
            curves[stage, key][int(rec["epoch"])].append(float(value))
    wanted = keys is None or "success_rate" in keys
    for rec in read_jsonl(evals, bad_lines="warn", require_number="epoch") if wanted else []:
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
    fig, axes = grid(len(panels))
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
    save_png(fig, out_png, top=top)
    return titles


def _panel_order(panel: tuple[str, str]) -> tuple:
    stage, key = panel
    # Stage I before Stage II, evaluation last; train/ before val/ within a stage.
    rank = {"tokenizer": 0, "policy": 1, "eval": 3}.get(stage, 2)
    return rank, stage, key.split("/", 1)[-1], key
