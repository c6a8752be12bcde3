"""matplotlib figures without pyplot: a grid of panels on an Agg canvas, saved as PNG atomically.

matplotlib is imported inside the functions (the CLI stays fast), and no global backend is
touched. A PNG is a derived picture (training redraws curves.png as it resumes): it is replaced
atomically, never left half-written; a command that takes a user's output path checks it
(outpath.guard_output) itself.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

from arpctl.util.fsutil import atomic_write_bytes


def grid(n: int, ncols_max: int = 4, panel: tuple[float, float] = (3.6, 2.6)):
    from matplotlib.figure import Figure

    ncols = max(1, min(ncols_max, n))
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(panel[0] * ncols, panel[1] * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel().tolist()
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes[:n]


def save_png(fig, out_png: str | Path, top: float | None = None) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.tight_layout(rect=(0, 0, 1, top) if top else None)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(out_png, buf.getvalue())
