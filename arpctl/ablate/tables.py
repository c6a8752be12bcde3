"""Ablation tables in the paper's shape: mean ± std over seeds, what beats noise, 4 formats.

Conventions (the same in every format):
- A cell is the list of per-seed results; its summary is the mean, the sample std (ddof=1) and
  n (seeds; and episodes per evaluation where the seeds' samples are per-episode). One seed has
  no sample std: the cell prints the mean alone (json/csv: std null/empty).
- A missing cell (no results) is "—" in markdown, "---" in LaTeX, empty in csv, null in json;
  never zero, never best.
- Best per column: the highest mean (lowest where higher_is_better is False) among the variant
  rows, compared on the unrounded means; the first in row order wins an exact tie. Baseline rows
  (e.g. BC) never are the best, but their difference to it is tested like any row's.
- Every other row is tested against the best (ablate/significance.py: a paired hierarchical
  bootstrap; csv/json carry the 95% interval of best - row as ci_low/ci_high and tied_with_best).
  The best is bold only when every other row is below it beyond noise. Otherwise it and the rows
  tied with it carry a dagger (†), and no row is bold. A published table (the paper's numbers,
  which come without their seeds) is bolded as published.
- "Avg." is added when there are 2+ columns that share direction and unit: the mean over the
  columns of the cell means, missing if any column is missing. Its std is the std over seeds of
  the per-seed averages when every column has the same number of seeds (values are taken to be
  in the same seed order, as the grid runner writes them); otherwise it has none. Its bootstrap
  replicates are the mean over the columns of the columns' replicates.
- Unit "%": results are fractions in [0, 1], printed as percentages with one decimal (83.6).
  Unit "": printed with 4 significant digits (std with 2). csv and json keep the raw numbers.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Sequence

from arpctl.ablate import significance
from arpctl.ablate.significance import SeedSample, value_sample
from arpctl.util.errors import ArpctlError, UsageError

if TYPE_CHECKING:
    import numpy as np

    from arpctl.ablate.specs import AblationSpec

FORMATS = ("markdown", "csv", "json", "latex")
AVERAGE = "Avg."
DAGGER = "†"
_TIE = dict(rel_tol=1e-9, abs_tol=1e-12)


@dataclass(frozen=True)
class Column:
    name: str
    higher_is_better: bool = True
    unit: str = "%"    # "%" (fractions shown as percentages) or ""


@dataclass(frozen=True)
class Cell:
    mean: float | None    # None: missing
    std: float | None     # None: missing, or fewer than 2 seeds
    n: int                # seeds
    values: list[float]
    episodes: int | None = None   # episodes per evaluation, when every seed was resampled per episode
    best: bool = False            # the column's best variant (the row the others are tested against)
    bold: bool = False            # the best, and every other row is below it beyond noise
    tied: bool | None = None      # not distinguishable from the best (None: the best itself, or missing)
    dagger: bool = False          # one of the rows the best is not distinguishable from (itself included)
    ci: tuple[float, float] | None = None   # the 95% bootstrap interval of best - this row


@dataclass
class AblationTable:
    title: str
    caption: str
    rows: list[str]                                             # row labels: variants in spec order, then baselines
    columns: list[Column]
    markers: dict[str, dict[str, bool]] = field(default_factory=dict)   # variant row -> {marker column: on}
    values: dict[tuple[str, str], list[float]] = field(default_factory=dict)  # (row, column) -> seeds
    average: bool = True                                        # add "Avg." where it makes sense
    label: str = ""                                             # LaTeX \label
    # what each seed measured, for the bootstrap; a cell without them is resampled over its values
    samples: dict[tuple[str, str], list[SeedSample]] = field(default_factory=dict)
    baseline_rows: list[str] = field(default_factory=list)      # shown apart, never the best, still tested
    published: bool = False                                     # the paper's numbers: bold as published

    def __post_init__(self) -> None:
        if len(set(self.rows)) != len(self.rows):
            raise UsageError(f"table {self.title!r}: duplicate row labels {self.rows}")
        names = [c.name for c in self.columns]
        if len(set(names)) != len(names) or AVERAGE in names:
            raise UsageError(f"table {self.title!r}: column names must be unique and not {AVERAGE!r}, got {names}")
        for col in self.columns:
            if col.unit not in ("%", ""):
                raise UsageError(f"table {self.title!r}: column {col.name!r}: unit must be \"%\" or \"\", got {col.unit!r}")
        for (row, col), seeds in self.values.items():
            if row not in self.rows or col not in names:
                raise UsageError(f"table {self.title!r}: value for unknown cell ({row!r}, {col!r})")
            for v in seeds:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ArpctlError(f"table {self.title!r}: cell ({row!r}, {col!r}): expected finite numbers, got {v!r}")
        for key, samples in self.samples.items():
            if len(samples) != len(self.values.get(key, [])):
                raise UsageError(f"table {self.title!r}: cell {key}: {len(samples)} seed samples for "
                                 f"{len(self.values.get(key, []))} values")
        unknown = sorted(set(self.baseline_rows) - set(self.rows))
        if unknown:
            raise UsageError(f"table {self.title!r}: baseline rows {unknown} are not rows")
        marker_columns = self.marker_columns
        for row, marks in self.markers.items():
            if row not in self.variant_rows or list(marks) != marker_columns:
                raise UsageError(f"table {self.title!r}: markers of row {row!r} must name the rows' "
                                 f"marker columns {marker_columns}, got {list(marks)}")
        if self.markers and set(self.markers) != set(self.variant_rows):
            raise UsageError(f"table {self.title!r}: markers missing for rows "
                             f"{sorted(set(self.variant_rows) - set(self.markers))}")

    @property
    def variant_rows(self) -> list[str]:
        return [r for r in self.rows if r not in self.baseline_rows]

    @property
    def marker_columns(self) -> list[str]:
        return list(next(iter(self.markers.values()))) if self.markers else []

    @property
    def display_columns(self) -> list[Column]:
        """The metric columns, plus "Avg." when the table has one."""
        cols = list(self.columns)
        kinds = {(c.higher_is_better, c.unit) for c in cols}
        if self.average and len(cols) >= 2 and len(kinds) == 1:
            hib, unit = kinds.pop()
            cols.append(Column(AVERAGE, hib, unit))
        return cols

    def seed_samples(self, row: str, col: str) -> list[SeedSample]:
        """What the bootstrap resamples in a cell: its stored samples, else its values (seeds 0, 1, ...)."""
        values = self.values.get((row, col), [])
        return self.samples.get((row, col)) or [value_sample(i, v) for i, v in enumerate(values)]

    def cells(self) -> dict[tuple[str, str], Cell]:
        """Every (row, display column) summarised, with each column's best and the rows tied with it."""
        cells = {}
        for row in self.rows:
            for col in self.columns:
                cells[row, col.name] = _with_episodes(summarise(self.values.get((row, col.name), [])),
                                                      self.seed_samples(row, col.name))
            if any(c.name == AVERAGE for c in self.display_columns):
                cells[row, AVERAGE] = _average([cells[row, c.name] for c in self.columns])
        replicates = None if self.published else self._replicates()
        for col in self.display_columns:
            _mark_best(cells, col, self.rows, self.variant_rows,
                       None if replicates is None else {r: replicates[r, col.name] for r in self.rows})
        return cells

    def _replicates(self) -> dict[tuple[str, str], "np.ndarray | None"]:
        """Bootstrap replicates per (row, display column); None where the cell cannot be resampled."""
        out = {}
        for row in self.rows:
            for col in self.columns:
                samples = self.seed_samples(row, col.name)
                out[row, col.name] = (significance.replicates(samples, significance.private_key(row, col.name))
                                      if significance.testable(samples) else None)
            per_column = [out[row, c.name] for c in self.columns]
            out[row, AVERAGE] = (None if any(r is None for r in per_column)
                                 else sum(per_column) / len(per_column))
        return out


def _with_episodes(cell: Cell, samples: list[SeedSample]) -> Cell:
    episodes = {s.episodes for s in samples}
    return replace(cell, episodes=episodes.pop()) if len(episodes) == 1 and cell.n else cell


def _mark_best(cells: dict, col: Column, rows: list[str], variant_rows: list[str],
               replicates: dict[str, "np.ndarray | None"] | None) -> None:
    """Mark the column's best variant, test every other row against it, bold it only if it beats them all."""
    present = [r for r in variant_rows if cells[r, col.name].mean is not None]
    if not present:
        return
    extreme = (max if col.higher_is_better else min)(cells[r, col.name].mean for r in present)
    best = next(r for r in present if math.isclose(cells[r, col.name].mean, extreme, **_TIE))  # the first of equals
    others = [r for r in rows if r != best and cells[r, col.name].mean is not None]
    if replicates is None:  # published numbers: bold the best and its exact ties, as the paper does
        for r in [best, *others]:
            if r in variant_rows and math.isclose(cells[r, col.name].mean, cells[best, col.name].mean, **_TIE):
                cells[r, col.name] = replace(cells[r, col.name], best=r == best, bold=True)
        return
    # a row not yet trained might be the best, and a row alone beats nothing: neither may be bold
    below_beyond_noise = bool(others) and len(others) == len(rows) - 1
    any_tied = False
    for r in others:
        diff = significance.difference(replicates[best], replicates[r],
                                       cells[best, col.name].mean - cells[r, col.name].mean,
                                       min(cells[best, col.name].n, cells[r, col.name].n))
        below = diff.low is not None and (diff.low > 0 if col.higher_is_better else diff.high < 0)
        below_beyond_noise &= below
        any_tied |= diff.tied
        cells[r, col.name] = replace(cells[r, col.name], tied=diff.tied, dagger=diff.tied,
                                     ci=None if diff.low is None else (diff.low, diff.high))
    cells[best, col.name] = replace(cells[best, col.name], best=True, bold=below_beyond_noise, dagger=any_tied)


def summarise(values: Sequence[float]) -> Cell:
    values = [float(v) for v in values]
    n = len(values)
    if n == 0:
        return Cell(None, None, 0, [])
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return Cell(mean, std, n, values)


def _average(cells: list[Cell]) -> Cell:
    if any(c.mean is None for c in cells):
        return Cell(None, None, 0, [])
    episodes = {c.episodes for c in cells}
    episodes = episodes.pop() if len(episodes) == 1 else None
    counts = {c.n for c in cells}
    if len(counts) == 1:
        per_seed = [sum(c.values[i] for c in cells) / len(cells) for i in range(counts.pop())]
        return replace(summarise(per_seed), episodes=episodes)
    return Cell(sum(c.mean for c in cells) / len(cells), None, min(counts), [], episodes=episodes)


def table_for_spec(spec: AblationSpec, columns: Sequence[str | Column],
                   values: dict[tuple[str, str], list[float]], average: bool = True,
                   samples: dict[tuple[str, str], list[SeedSample]] | None = None,
                   baselines: Sequence[str] = ()) -> AblationTable:
    """The table of a spec; `values` (and `samples`) are keyed by (variant or baseline name, column name).

    Columns given as names take the spec metric's direction and unit. `baselines` are names in
    specs.BASELINES; their rows follow the variants'.
    """
    from arpctl.ablate.specs import BASELINES

    cols = [c if isinstance(c, Column) else Column(c, spec.metric.higher_is_better, spec.metric.unit)
            for c in columns]
    label_of = {v.name: v.label for v in spec.variants}
    label_of.update({BASELINES[b].name: BASELINES[b].label for b in baselines})
    by_label, samples_by_label = {}, {}
    for (name, col), seeds in values.items():
        if name not in label_of:
            raise UsageError(f"{spec.path}: no variant {name!r} (expected one of {', '.join(label_of)})")
        by_label[label_of[name], col] = list(seeds)
    for (name, col), seed_samples in (samples or {}).items():
        samples_by_label[label_of[name], col] = list(seed_samples)
    baseline_rows = [BASELINES[b].label for b in baselines]
    return AblationTable(
        title=spec.title,
        caption=spec.caption,
        rows=[v.label for v in spec.variants] + baseline_rows,
        columns=cols,
        markers={v.label: dict(v.markers) for v in spec.variants} if spec.marker_columns else {},
        values=by_label,
        average=average,
        label=f"tab:ablation-{spec.name}",
        samples=samples_by_label,
        baseline_rows=baseline_rows,
    )


def paper_table(spec: AblationSpec) -> AblationTable:
    """The paper's published numbers for a spec (one value per cell), to print beside ours."""
    columns: list[str] = []
    for v in spec.variants:
        columns += [c for c in v.paper if c not in columns]
    scale = 100.0 if spec.metric.unit == "%" else 1.0
    values = {(v.name, c): [x / scale] for v in spec.variants for c, x in v.paper.items()}
    table = table_for_spec(spec, columns, values)
    table.title = f"{spec.title} (paper)"
    table.label = f"tab:paper-{spec.name}"
    table.published = True
    return table


def render(table: AblationTable, fmt: str) -> str:
    renderers = {"markdown": _markdown, "csv": _csv, "json": _json, "latex": _latex}
    if fmt not in renderers:
        raise UsageError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    return renderers[fmt](table)


def _number(value: float, unit: str, digits: int) -> str:
    return f"{100 * value:.1f}" if unit == "%" else f"{value:.{digits}g}"


def _n_text(n: int, episodes: int | None) -> str:
    return f"{n} × {episodes}" if episodes else f"{n}"


def _common_n(table: AblationTable, cells: dict) -> tuple[int, int | None] | None:
    """The (seeds, episodes) most cells share; cells that differ print their own n."""
    counts: dict[tuple[int, int | None], int] = {}
    for (_, col), cell in cells.items():
        if cell.mean is not None and col != AVERAGE:
            counts[cell.n, cell.episodes] = counts.get((cell.n, cell.episodes), 0) + 1
    return max(counts, key=counts.get) if counts else None


def notes(table: AblationTable, cells: dict | None = None) -> list[str]:
    """The lines under a table: n, and how the best and the ties were decided."""
    cells = table.cells() if cells is None else cells
    if table.published:
        return ["Published numbers; best in bold."]
    common = _common_n(table, cells)
    lines = []
    if common is not None:
        seeds, episodes = common
        lines.append(f"n = {_n_text(seeds, episodes)} (seeds × episodes per evaluation; top-5 score per seed)."
                     if episodes else f"n = {seeds} seed{'s' if seeds != 1 else ''}.")
    resampled = "seeds, then episodes within each seed" if common and common[1] else "seeds"
    lines.append(f"Bold: the best, when every other row is below it beyond noise (the 95% paired bootstrap "
                 f"interval of best - row excludes 0; {significance.RESAMPLES} resamples of {resampled}).")
    if any(c.dagger for c in cells.values()):
        lines.append(f"{DAGGER} not distinguishable from the best of its column (the interval contains 0, or a "
                     "cell has one seed): no row of that column is bold.")
    if table.baseline_rows:
        lines.append(f"{', '.join(table.baseline_rows)}: a baseline; never the best, but tested against it.")
    return lines


def _cell_parts(cell: Cell, col: Column) -> tuple[str, str] | None:
    """(mean, std) as printed, std empty for one seed; None when missing."""
    if cell.mean is None:
        return None
    std = "" if cell.std is None else _number(cell.std, col.unit, 2)
    return _number(cell.mean, col.unit, 4), std


def _cell_text(cell: Cell, col: Column, missing: str, bold: str, plus_minus: str, dagger: str,
               common: tuple[int, int | None] | None) -> str:
    """`mean ± std` of a cell in one output format; `bold` is a format string for a significant best mean."""
    parts = _cell_parts(cell, col)
    if parts is None:
        return missing
    mean, std = parts
    mean = bold.format(mean) if cell.bold else mean
    text = f"{mean}{plus_minus}{std}" if std else mean
    if cell.dagger:
        text += dagger
    if common is not None and (cell.n, cell.episodes) != common and col.name != AVERAGE:
        text += f" (n = {_n_text(cell.n, cell.episodes)})"
    return text


def _markdown(table: AblationTable) -> str:
    cells = table.cells()
    cols = table.display_columns
    common = _common_n(table, cells)
    header = ["Variant", *table.marker_columns, *[c.name for c in cols]]
    align = [":--"] + [":-:"] * len(table.marker_columns) + ["--:"] * len(cols)
    lines = [f"**{table.title}**", "", _md_row(map(_md_escape, header)), _md_row(align)]
    for row in table.rows:
        if row in table.baseline_rows:  # set apart: italic, no check marks
            out = [f"*{_md_escape(row)}*"] + [""] * len(table.marker_columns)
        else:
            out = [_md_escape(row)] + ["✓" if table.markers[row][m] else "×" for m in table.marker_columns]
        out += [_cell_text(cells[row, col.name], col, "—", "**{}**", " ± ", f" {DAGGER}", common) for col in cols]
        lines.append(_md_row(out))
    lines.append("")
    if table.caption:
        lines.append(table.caption)
    lines += notes(table, cells)
    return "\n".join(lines) + "\n"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def _md_row(cells) -> str:
    return "| " + " | ".join(cells) + " |"


def _optional(value) -> str:
    """A csv field: empty for None, true/false for bools, repr() for floats (it round-trips exactly)."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


CSV_PARTS = ("mean", "std", "n", "episodes", "best", "tied_with_best", "ci_low", "ci_high")


def _csv(table: AblationTable) -> str:
    cells = table.cells()
    cols = table.display_columns
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["variant", "baseline", *table.marker_columns,
                     *[f"{c.name} {part}" for c in cols for part in CSV_PARTS]])
    for row in table.rows:
        marks = table.markers.get(row)
        out: list[str] = [row, _optional(row in table.baseline_rows)]
        out += [_optional(marks[m]) if marks else "" for m in table.marker_columns]
        for col in cols:
            cell = _json_cell(cells[row, col.name])
            out += ([_optional(cell[part]) for part in CSV_PARTS] if cell else
                    ["", "", "0", "", "", "", "", ""])
        writer.writerow(out)
    return buf.getvalue()


def _json(table: AblationTable) -> str:
    cells = table.cells()
    cols = table.display_columns
    doc = {
        "title": table.title,
        "caption": table.caption,
        "notes": notes(table, cells),
        "significance": None if table.published else {
            "method": "paired hierarchical bootstrap (seeds, then episodes within each seed); "
                      "ci_low/ci_high: percentile interval of best - row",
            "level": significance.LEVEL, "resamples": significance.RESAMPLES, "rng_seed": significance.RNG_SEED},
        "marker_columns": table.marker_columns,
        "columns": [{"name": c.name, "higher_is_better": c.higher_is_better, "unit": c.unit,
                     "average": c.name == AVERAGE, **_column_verdict(table, cells, c)} for c in cols],
        "rows": [{
            "label": row,
            "baseline": row in table.baseline_rows,
            "markers": dict(table.markers.get(row, {})),
            "cells": {c.name: _json_cell(cells[row, c.name]) for c in cols},
        } for row in table.rows],
    }
    return json.dumps(doc, indent=2) + "\n"


def _column_verdict(table: AblationTable, cells: dict, col: Column) -> dict:
    """The column's best row, and whether it beats every other row beyond noise."""
    best = next((r for r in table.rows if cells[r, col.name].best), None)
    return {"best": best, "best_beyond_noise": bool(best and cells[best, col.name].bold)}


def _json_cell(cell: Cell) -> dict | None:
    if cell.mean is None:
        return None
    return {"mean": cell.mean, "std": cell.std, "n": cell.n, "episodes": cell.episodes, "values": cell.values,
            "best": cell.best, "tied_with_best": cell.tied,
            "ci_low": None if cell.ci is None else cell.ci[0], "ci_high": None if cell.ci is None else cell.ci[1]}


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#",
                  "$": r"\$", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def _latex(table: AblationTable) -> str:
    """booktabs, check marks as the paper's source writes them ($\\checkmark$ / $\\times$)."""
    cells = table.cells()
    cols = table.display_columns
    common = _common_n(table, cells)
    spec = "l" + "c" * len(table.marker_columns) + "c" * len(cols)
    header = ["Variant", *table.marker_columns, *[c.name for c in cols]]
    caption = latex_escape(" ".join([table.caption or table.title, *notes(table, cells)]))
    caption = caption.replace(DAGGER, r"$^\dagger$").replace("×", r"$\times$")
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        rf"\caption{{{caption}}}",
    ]
    if table.label:
        lines.append(rf"\label{{{table.label}}}")  # a key, not text: \label{a_b} is valid
    lines += [rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
              " & ".join(latex_escape(h) for h in header) + r" \\", r"\midrule"]
    for i, row in enumerate(table.rows):
        if row in table.baseline_rows:
            if i and table.rows[i - 1] not in table.baseline_rows:
                lines.append(r"\midrule")  # baselines set apart below the variants
            out = [rf"\textit{{{latex_escape(row)}}}"] + [""] * len(table.marker_columns)
        else:
            out = [latex_escape(row)]
            out += [r"$\checkmark$" if table.markers[row][m] else r"$\times$" for m in table.marker_columns]
        out += [_cell_text(cells[row, col.name], col, "---", r"\textbf{{{}}}", r" $\pm$ ", r"$^\dagger$", common)
                for col in cols]
        lines.append(" & ".join(out) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def _signed(value: float, unit: str) -> str:
    return f"{100 * value:+.1f}" if unit == "%" else f"{value:+.3g}"


def differences(table: AblationTable) -> list[str]:
    """One line per column: its best, then each row's best - row with its 95% interval (the demo prints these)."""
    cells = table.cells()
    unit = {c.unit for c in table.display_columns}
    points = " (percentage points)" if unit == {"%"} else ""
    lines = [f"Best - row, 95% bootstrap interval{points}; {DAGGER} tied with the best:"]
    for col in table.display_columns:
        best = next((r for r in table.rows if cells[r, col.name].best), None)
        if best is None:
            lines.append(f"  {col.name}: no results")
            continue
        parts = []
        for row in table.rows:
            cell = cells[row, col.name]
            if row == best or cell.mean is None:
                continue
            interval = ("untestable" if cell.ci is None else
                        f"[{_signed(cell.ci[0], col.unit)}, {_signed(cell.ci[1], col.unit)}]")
            diff = cells[best, col.name].mean - cell.mean
            parts.append(f"{row} {_signed(diff, col.unit)} {interval}{' ' + DAGGER if cell.tied else ''}")
        verdict = "beyond noise" if cells[best, col.name].bold else "not beyond noise"
        mean = _cell_parts(cells[best, col.name], col)[0]
        lines.append(f"  {col.name}: best {best} ({mean}, {verdict})" + (": " + "; ".join(parts) if parts else ""))
    return lines
