"""Ablation tables in the paper's shape: mean ± std over seeds, best per column in bold, 4 formats.

Conventions (the same in every format):
- A cell is the list of per-seed results; its summary is the mean, the sample std (ddof=1) and
  n. One seed has no sample std: the cell prints the mean alone (json/csv: std null/empty).
- A missing cell (no results) is "—" in markdown, "---" in LaTeX, empty in csv, null in json;
  never zero, never best.
- Best per column: the highest mean (lowest where higher_is_better is False), compared on the
  unrounded means; every cell tied with it (to 1e-9) is bold too.
- "Avg." is added when there are 2+ columns that share direction and unit: the mean over the
  columns of the cell means, missing if any column is missing. Its std is the std over seeds of
  the per-seed averages when every column has the same number of seeds (values are taken to be
  in the same seed order, as the grid runner writes them); otherwise it has none.
- Unit "%": results are fractions in [0, 1], printed as percentages with one decimal (83.6).
  Unit "": printed with 4 significant digits (std with 2). csv and json keep the raw numbers.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

from arpctl.util.errors import ArpctlError, UsageError

if TYPE_CHECKING:
    from arpctl.ablate.specs import AblationSpec

FORMATS = ("markdown", "csv", "json", "latex")
AVERAGE = "Avg."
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
    n: int
    values: list[float]
    best: bool = False


@dataclass
class AblationTable:
    title: str
    caption: str
    rows: list[str]                                             # variant labels, in spec order
    columns: list[Column]
    markers: dict[str, dict[str, bool]] = field(default_factory=dict)   # row -> {marker column: on}
    values: dict[tuple[str, str], list[float]] = field(default_factory=dict)  # (row, column) -> seeds
    average: bool = True                                        # add "Avg." where it makes sense
    label: str = ""                                             # LaTeX \label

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
        marker_columns = self.marker_columns
        for row, marks in self.markers.items():
            if row not in self.rows or list(marks) != marker_columns:
                raise UsageError(f"table {self.title!r}: markers of row {row!r} must name the rows' "
                                 f"marker columns {marker_columns}, got {list(marks)}")
        if self.markers and set(self.markers) != set(self.rows):
            raise UsageError(f"table {self.title!r}: markers missing for rows "
                             f"{sorted(set(self.rows) - set(self.markers))}")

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

    def cells(self) -> dict[tuple[str, str], Cell]:
        """Every (row, display column) summarised, with the best cells of each column marked."""
        cells = {}
        for row in self.rows:
            for col in self.columns:
                cells[row, col.name] = summarise(self.values.get((row, col.name), []))
            if any(c.name == AVERAGE for c in self.display_columns):
                cells[row, AVERAGE] = _average([cells[row, c.name] for c in self.columns])
        for col in self.display_columns:
            present = [cells[r, col.name].mean for r in self.rows if cells[r, col.name].mean is not None]
            if not present:
                continue
            best = max(present) if col.higher_is_better else min(present)
            for r in self.rows:
                cell = cells[r, col.name]
                if cell.mean is not None and math.isclose(cell.mean, best, **_TIE):
                    cells[r, col.name] = Cell(cell.mean, cell.std, cell.n, cell.values, best=True)
        return cells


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
    counts = {c.n for c in cells}
    if len(counts) == 1:
        per_seed = [sum(c.values[i] for c in cells) / len(cells) for i in range(counts.pop())]
        return summarise(per_seed)
    return Cell(sum(c.mean for c in cells) / len(cells), None, min(counts), [])


def table_for_spec(spec: AblationSpec, columns: Sequence[str | Column],
                   values: dict[tuple[str, str], list[float]], average: bool = True) -> AblationTable:
    """The table of a spec; `values` are keyed by (variant name, column name).

    Columns given as names take the spec metric's direction and unit.
    """
    cols = [c if isinstance(c, Column) else Column(c, spec.metric.higher_is_better, spec.metric.unit)
            for c in columns]
    label_of = {v.name: v.label for v in spec.variants}
    by_label = {}
    for (name, col), seeds in values.items():
        if name not in label_of:
            raise UsageError(f"{spec.path}: no variant {name!r} (expected one of {', '.join(label_of)})")
        by_label[label_of[name], col] = list(seeds)
    return AblationTable(
        title=spec.title,
        caption=spec.caption,
        rows=[v.label for v in spec.variants],
        columns=cols,
        markers={v.label: dict(v.markers) for v in spec.variants} if spec.marker_columns else {},
        values=by_label,
        average=average,
        label=f"tab:ablation-{spec.name}",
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
    return table


def render(table: AblationTable, fmt: str) -> str:
    renderers = {"markdown": _markdown, "csv": _csv, "json": _json, "latex": _latex}
    if fmt not in renderers:
        raise UsageError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    return renderers[fmt](table)


def _number(value: float, unit: str, digits: int) -> str:
    return f"{100 * value:.1f}" if unit == "%" else f"{value:.{digits}g}"


def _cell_parts(cell: Cell, col: Column) -> tuple[str, str] | None:
    """(mean, std) as printed, std empty for one seed; None when missing."""
    if cell.mean is None:
        return None
    std = "" if cell.std is None else _number(cell.std, col.unit, 2)
    return _number(cell.mean, col.unit, 4), std


def _cell_text(cell: Cell, col: Column, missing: str, bold: str, plus_minus: str) -> str:
    """`mean ± std` of a cell in one output format; `bold` is a format string for the best mean."""
    parts = _cell_parts(cell, col)
    if parts is None:
        return missing
    mean, std = parts
    mean = bold.format(mean) if cell.best else mean
    return f"{mean}{plus_minus}{std}" if std else mean


def _markdown(table: AblationTable) -> str:
    cells = table.cells()
    cols = table.display_columns
    header = ["Variant", *table.marker_columns, *[c.name for c in cols]]
    align = [":--"] + [":-:"] * len(table.marker_columns) + ["--:"] * len(cols)
    lines = [f"**{table.title}**", "", _md_row(map(_md_escape, header)), _md_row(align)]
    for row in table.rows:
        out = [_md_escape(row)] + ["✓" if table.markers[row][m] else "×" for m in table.marker_columns]
        out += [_cell_text(cells[row, col.name], col, "—", "**{}**", " ± ") for col in cols]
        lines.append(_md_row(out))
    if table.caption:
        lines += ["", table.caption]
    return "\n".join(lines) + "\n"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def _md_row(cells) -> str:
    return "| " + " | ".join(cells) + " |"


def _csv(table: AblationTable) -> str:
    cells = table.cells()
    cols = table.display_columns
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["variant", *table.marker_columns,
                     *[f"{c.name} {part}" for c in cols for part in ("mean", "std", "n")]])
    for row in table.rows:
        out: list[str] = [row] + ["true" if table.markers[row][m] else "false" for m in table.marker_columns]
        for col in cols:
            cell = cells[row, col.name]
            # repr() round-trips a float exactly.
            out += ["" if cell.mean is None else repr(cell.mean),
                    "" if cell.std is None else repr(cell.std), str(cell.n)]
        writer.writerow(out)
    return buf.getvalue()


def _json(table: AblationTable) -> str:
    cells = table.cells()
    cols = table.display_columns
    doc = {
        "title": table.title,
        "caption": table.caption,
        "marker_columns": table.marker_columns,
        "columns": [{"name": c.name, "higher_is_better": c.higher_is_better, "unit": c.unit,
                     "average": c.name == AVERAGE} for c in cols],
        "rows": [{
            "label": row,
            "markers": dict(table.markers.get(row, {})),
            "cells": {c.name: _json_cell(cells[row, c.name]) for c in cols},
        } for row in table.rows],
    }
    return json.dumps(doc, indent=2) + "\n"


def _json_cell(cell: Cell) -> dict | None:
    if cell.mean is None:
        return None
    return {"mean": cell.mean, "std": cell.std, "n": cell.n, "values": cell.values, "best": cell.best}


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#",
                  "$": r"\$", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def latex_escape(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def _latex(table: AblationTable) -> str:
    """booktabs, check marks as the paper's source writes them ($\\checkmark$ / $\\times$)."""
    cells = table.cells()
    cols = table.display_columns
    spec = "l" + "c" * len(table.marker_columns) + "c" * len(cols)
    header = ["Variant", *table.marker_columns, *[c.name for c in cols]]
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        rf"\caption{{{latex_escape(table.caption or table.title)}}}",
    ]
    if table.label:
        lines.append(rf"\label{{{table.label}}}")  # a key, not text: \label{a_b} is valid
    lines += [rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
              " & ".join(latex_escape(h) for h in header) + r" \\", r"\midrule"]
    for row in table.rows:
        out = [latex_escape(row)]
        out += [r"$\checkmark$" if table.markers[row][m] else r"$\times$" for m in table.marker_columns]
        out += [_cell_text(cells[row, col.name], col, "---", r"\textbf{{{}}}", r" $\pm$ ") for col in cols]
        lines.append(" & ".join(out) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"
