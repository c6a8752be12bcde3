import csv
import io
import json
import math
import re

import pytest

from arpctl.ablate.specs import load_spec
from arpctl.util.errors import ArpctlError, UsageError
from arpctl.ablate.tables import AVERAGE, AblationTable, Column, paper_table, render, summarise, table_for_spec


def success_table(a: str = "A", **kwargs) -> AblationTable:
    """Hand-checked: A ties B for best on MW-Hard; C is best on reach; A ties C on Avg."""
    return AblationTable(
        title="Core", caption="Success Rate (%).", rows=[a, "B", "C", "D"],
        columns=[Column("MW-Hard"), Column("reach")],
        markers={a if r == "A" else r: {"Align": r in "AC", "IRH": r in "AB"} for r in "ABCD"},
        values={(a, "MW-Hard"): [0.5, 0.7, 0.6], (a, "reach"): [0.2, 0.4, 0.3],
                ("B", "MW-Hard"): [0.55, 0.65, 0.6],  # mean 0.6000000000000001: still a tie
                ("C", "MW-Hard"): [0.1], ("C", "reach"): [0.8],
                ("D", "reach"): [0.0, 0.0]},
        **kwargs)


def error_table() -> AblationTable:
    return AblationTable(
        title="Errors", caption="", rows=["X", "Y", "Z"],
        columns=[Column("recon L1", higher_is_better=False, unit="")],
        values={("X", "recon L1"): [0.01234, 0.01236], ("Y", "recon L1"): [0.5]})


def test_summary_mean_and_sample_std():
    cell = summarise([0.5, 0.7, 0.6])
    assert cell.mean == pytest.approx(0.6) and cell.std == pytest.approx(0.1) and cell.n == 3
    assert summarise([0.25, 0.75]).std == pytest.approx(math.sqrt(0.125))
    one = summarise([0.3])
    assert one.mean == 0.3 and one.std is None and one.n == 1
    assert summarise([]).mean is None and summarise([]).n == 0


def test_best_ties_missing_and_average():
    cells = success_table().cells()
    # the first of equal means is the best; the others are tested against it, and none is bold
    assert [cells[r, "MW-Hard"].best for r in "ABCD"] == [True, False, False, False]
    assert [cells[r, "MW-Hard"].tied for r in "ABCD"] == [None, True, True, None]
    assert [cells[r, "MW-Hard"].dagger for r in "ABCD"] == [True, True, True, False]
    assert [cells[r, "reach"].best for r in "ABCD"] == [False, False, True, False]
    assert not any(cell.bold for cell in cells.values())  # a one-seed best (C) is tied with every row
    assert cells["C", "reach"].ci is None and cells["A", "reach"].tied
    assert cells["D", "MW-Hard"].mean is None and cells["B", "reach"].mean is None
    # Avg. over columns: A from per-seed averages [.35, .55, .45]; C from one seed each.
    assert cells["A", AVERAGE].mean == pytest.approx(0.45) and cells["A", AVERAGE].std == pytest.approx(0.1)
    assert cells["C", AVERAGE].mean == pytest.approx(0.45) and cells["C", AVERAGE].std is None
    assert cells["B", AVERAGE].mean is None and cells["D", AVERAGE].mean is None
    assert [cells[r, AVERAGE].best for r in "ABCD"] == [True, False, False, False]
    assert cells["C", AVERAGE].tied


def test_lower_is_better_and_missing_never_best():
    cells = error_table().cells()
    assert [cells[r, "recon L1"].best for r in "XYZ"] == [True, False, False]
    assert cells["Z", "recon L1"].tied is None and not cells["Z", "recon L1"].dagger
    assert cells["X", "recon L1"].mean == pytest.approx(0.01235)
    # One column: no Avg.
    assert [c.name for c in error_table().display_columns] == ["recon L1"]


def test_no_average_for_mixed_columns_or_when_off():
    mixed = AblationTable("m", "", ["A"], [Column("sr"), Column("err", False, "")],
                          values={("A", "sr"): [0.5], ("A", "err"): [0.1]})
    assert AVERAGE not in [c.name for c in mixed.display_columns]
    assert AVERAGE not in [c.name for c in success_table(average=False).display_columns]


def test_markdown_cells():
    lines = render(success_table(), "markdown").splitlines()
    assert lines[0] == "**Core**"
    assert lines[2] == "| Variant | Align | IRH | MW-Hard | reach | Avg. |"
    rows = {line.split(" | ")[0][2:]: line for line in lines[4:8]}
    # ties with the best carry a dagger and nobody is bold; a cell off the common n says its own
    assert rows["A"] == "| A | ✓ | ✓ | 60.0 ± 10.0 † | 30.0 ± 10.0 † | 45.0 ± 10.0 † |"
    assert rows["B"] == "| B | × | ✓ | 60.0 ± 5.0 † | — | — |"
    assert rows["C"] == "| C | ✓ | × | 10.0 † (n = 1) | 80.0 † (n = 1) | 45.0 † |"
    # A zero success rate is a result, not a missing cell.
    assert rows["D"] == "| D | × | × | — | 0.0 ± 0.0 † (n = 2) | — |"
    assert "**" not in "".join(lines[2:])
    notes = lines[lines.index("Success Rate (%).") + 1:]
    assert notes[0] == "n = 3 seeds."
    assert notes[1].startswith("Bold: the best, when every other row is below it beyond noise")
    assert notes[2].startswith("† not distinguishable from the best")


def test_markdown_errors_in_significant_digits():
    text = render(error_table(), "markdown")
    assert "| X | 0.01235 ± 1.4e-05 † |" in text
    assert "| Y | 0.5 † (n = 1) |" in text and "| Z | — |" in text


def test_csv_parses_back_to_the_same_numbers():
    table = success_table()
    cells = table.cells()
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    assert [r["variant"] for r in rows] == table.rows
    assert [r["Align"] for r in rows] == ["true", "false", "true", "false"]
    for r in rows:
        for col in ["MW-Hard", "reach", AVERAGE]:
            cell = cells[r["variant"], col]
            assert (float(r[f"{col} mean"]) if r[f"{col} mean"] else None) == cell.mean
            assert (float(r[f"{col} std"]) if r[f"{col} std"] else None) == cell.std
            assert int(r[f"{col} n"]) == cell.n
            assert r[f"{col} tied_with_best"] == {None: "", True: "true", False: "false"}[cell.tied]
            assert (float(r[f"{col} ci_low"]) if r[f"{col} ci_low"] else None) == (cell.ci and cell.ci[0])
    assert rows[1]["reach mean"] == "" and rows[3]["reach mean"] == "0.0"
    assert [r["MW-Hard best"] for r in rows] == ["true", "false", "false", ""]
    assert [r["baseline"] for r in rows] == ["false"] * 4


def test_json_parses_back_to_the_same_numbers():
    table = success_table()
    cells = table.cells()
    doc = json.loads(render(table, "json"))
    assert doc["title"] == "Core" and doc["marker_columns"] == ["Align", "IRH"]
    assert [c["name"] for c in doc["columns"]] == ["MW-Hard", "reach", AVERAGE]
    assert [c["average"] for c in doc["columns"]] == [False, False, True]
    for row in doc["rows"]:
        assert row["markers"] == table.markers[row["label"]]
        for col, got in row["cells"].items():
            cell = cells[row["label"], col]
            if cell.mean is None:
                assert got is None
            else:
                assert got == {"mean": cell.mean, "std": cell.std, "n": cell.n, "episodes": None,
                               "values": cell.values, "best": cell.best, "tied_with_best": cell.tied,
                               "ci_low": cell.ci and cell.ci[0], "ci_high": cell.ci and cell.ci[1]}
    assert doc["rows"][0]["cells"]["MW-Hard"]["values"] == [0.5, 0.7, 0.6]
    assert doc["columns"][0]["best"] == "A" and doc["columns"][0]["best_beyond_noise"] is False
    assert doc["significance"]["level"] == 0.95 and doc["notes"][0] == "n = 3 seeds."


def _unescaped_amps(line: str) -> int:
    return len(re.findall(r"(?<!\\)&", line))


def test_latex_booktabs_shape():
    # every special character in a label is escaped
    text = render(success_table(a="a_b & 50%#"), "latex")
    lines = text.splitlines()
    assert re.findall(r"\\begin\{(\w+)\}", text) == ["table", "tabular"]
    assert re.findall(r"\\end\{(\w+)\}", text) == ["tabular", "table"]
    top, mid, bottom = (lines.index(r) for r in (r"\toprule", r"\midrule", r"\bottomrule"))
    assert top < mid < bottom
    spec = re.search(r"\\begin\{tabular\}\{(\w+)\}", text).group(1)
    ncols = 1 + 2 + 3  # label, two marker columns, two metrics + Avg.
    assert len(spec) == ncols
    body = lines[mid + 1:bottom]
    assert len(body) == 4
    for line in [lines[mid - 1], *body]:
        assert _unescaped_amps(line) == ncols - 1 and line.endswith(r"\\")
    assert body[0].startswith(r"a\_b \& 50\%\# & $\checkmark$ & $\checkmark$ & 60.0 $\pm$ 10.0$^\dagger$")
    assert body[1] == r"B & $\times$ & $\checkmark$ & 60.0 $\pm$ 5.0$^\dagger$ & --- & --- \\"
    assert r"\caption{Success Rate (\%). n = 3 seeds. Bold: the best" in text
    assert r"95\% paired bootstrap" in text and r"$^\dagger$ not distinguishable" in text
    assert r"\textbf" not in text


def test_table_for_spec_uses_labels_and_markers():
    spec = load_spec("core")
    table = table_for_spec(spec, ["MW-Hard"], {("arp", "MW-Hard"): [0.7, 0.9], ("none", "MW-Hard"): [0.2]})
    assert table.rows == ["Neither", "+ Align", "+ IRH", "ARP (Ours)"]
    assert table.markers["+ IRH"] == {"Align": False, "IRH": True}
    cells = table.cells()
    assert cells["ARP (Ours)", "MW-Hard"].best and cells["ARP (Ours)", "MW-Hard"].mean == pytest.approx(0.8)
    assert cells["Neither", "MW-Hard"].tied  # one seed against two: too few to tell
    assert cells["+ Align", "MW-Hard"].mean is None
    with pytest.raises(UsageError, match="no variant 'full'"):
        table_for_spec(spec, ["MW-Hard"], {("full", "MW-Hard"): [0.5]})


def test_paper_table_prints_the_published_numbers():
    text = render(paper_table(load_spec("quantizer")), "markdown")
    assert "| Ours (FSQ) | **83.6** | **65.8** | **74.7** |" in text
    assert "| Obs-Cond. | 68.7 | 62.4 | 65.5 |" in text


def test_bad_inputs():
    with pytest.raises(UsageError, match="--format: expected one of markdown, csv, json, latex"):
        render(success_table(), "html")
    with pytest.raises(UsageError, match=r"unknown cell \('E', 'MW-Hard'\)"):
        AblationTable("t", "", ["A"], [Column("MW-Hard")], values={("E", "MW-Hard"): [0.5]})
    with pytest.raises(ArpctlError, match="expected finite numbers, got nan"):
        AblationTable("t", "", ["A"], [Column("c")], values={("A", "c"): [float("nan")]})
    with pytest.raises(UsageError, match="markers missing for rows"):
        AblationTable("t", "", ["A", "B"], [Column("c")], markers={"A": {"IRH": True}})
