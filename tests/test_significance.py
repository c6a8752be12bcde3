"""Which rows an ablation table calls distinguishable from the best: the bootstrap, and how each format shows it."""

import csv
import io
import json

import numpy as np
import pytest

from arpctl.ablate.cells import evaluation_sample
from arpctl.ablate.significance import centred_interval, episode_sample, private_key, replicates
from arpctl.ablate.tables import AblationTable, Column, render
from arpctl.train.run_folder import top5_score

TASK = "reach-v3"


def episode_cell(p: float, data_seed: int, seeds: int = 3, evaluations: int = 10, episodes: int = 20) -> list:
    """Seeds of simulated Meta-World evaluations: each episode succeeds with probability p."""
    rng = np.random.default_rng(data_seed)
    return [episode_sample(s, (rng.random((evaluations, episodes)) < p).astype(int).tolist()) for s in range(seeds)]


def table_of(cells: dict, baselines=()) -> AblationTable:
    samples = {(row, TASK): seeds for row, seeds in cells.items()}
    values = {key: [s.statistic() for s in seeds] for key, seeds in samples.items()}
    return AblationTable("T", "Success Rate (%).", list(cells), [Column(TASK)], values=values, samples=samples,
                         baseline_rows=list(baselines))


def test_clearly_different_rows_are_distinguishable_and_the_best_is_bold():
    cells = table_of({"good": episode_cell(0.9, 1), "bad": episode_cell(0.3, 2)}).cells()
    good, bad = cells["good", TASK], cells["bad", TASK]
    assert good.best and good.bold and not good.dagger
    assert bad.tied is False and 0 < bad.ci[0] < good.mean - bad.mean < bad.ci[1]


def test_nearly_equal_rows_are_tied_and_nobody_is_bold():
    cells = table_of({"a": episode_cell(0.6, 3), "b": episode_cell(0.58, 4)}).cells()
    best = next(r for r in "ab" if cells[r, TASK].best)
    other = "b" if best == "a" else "a"
    assert cells[other, TASK].tied and cells[other, TASK].ci[0] < 0 < cells[other, TASK].ci[1]
    assert cells[best, TASK].dagger and cells[other, TASK].dagger
    assert not any(c.bold for c in cells.values())


def test_identical_rows_differ_by_exactly_zero_in_every_resample():
    """Rows sharing seeds share their draws (a paired bootstrap): the same data gives a zero difference."""
    same = episode_cell(0.7, 5)
    cells = table_of({"a": same, "b": same}).cells()
    assert cells["b", TASK].ci == (0.0, 0.0) and cells["b", TASK].tied


def test_intervals_are_reproducible_and_independent_of_row_order():
    rows = {"a": episode_cell(0.8, 6), "b": episode_cell(0.6, 7), "c": episode_cell(0.75, 8)}
    first = table_of(rows)
    assert render(first, "json") == render(table_of(rows), "json")
    reordered, cells = table_of(dict(reversed(rows.items()))).cells(), first.cells()
    for row in rows:
        assert reordered[row, TASK].ci == cells[row, TASK].ci
    assert np.array_equal(replicates(rows["a"], private_key("a", TASK)), replicates(rows["a"], private_key("a", TASK)))


def test_a_best_is_not_bold_while_a_row_is_missing_or_alone():
    """A partly trained ablation: the rows not yet trained print as missing, and could be the best."""
    rows = {"good": episode_cell(0.9, 1), "bad": episode_cell(0.3, 2)}
    partial = table_of({**rows, "pending": []}).cells()
    assert partial["good", TASK].best and not partial["good", TASK].bold
    assert partial["bad", TASK].ci[0] > 0  # still tested against the best
    assert table_of(rows).cells()["good", TASK].bold
    alone = table_of({"good": rows["good"], "pending": []}).cells()
    assert alone["good", TASK].best and not alone["good", TASK].bold


def test_one_seed_is_never_a_winner():
    cells = table_of({"good": episode_cell(0.95, 9, seeds=1), "bad": episode_cell(0.05, 10, seeds=1)}).cells()
    assert cells["bad", TASK].tied and cells["bad", TASK].ci is None
    assert not cells["good", TASK].bold


def test_one_seed_interval_resamples_episodes_only_and_is_not_widened():
    """benchmarks/quality.py's ARP-vs-BC interval at one seed: the runs fixed, episodes resampled."""
    good, bad = episode_cell(0.8, 11, seeds=1), episode_cell(0.4, 12, seeds=1)
    diff = replicates(good, 0) - replicates(bad, 0)
    observed = good[0].statistic() - bad[0].statistic()
    low, high = centred_interval(diff, observed, seeds=1)
    assert 0 < low < observed < high
    # the same replicates as if from 4 seeds are widened by sqrt(4/3) about the observed difference
    low4, high4 = centred_interval(diff, observed, seeds=4)
    assert np.isclose(observed - low4, np.sqrt(4 / 3) * (observed - low))
    assert np.isclose(high4 - observed, np.sqrt(4 / 3) * (high - observed))
    # equal outcomes on both sides (paired draws): exactly zero
    assert centred_interval(replicates(good, 0) - replicates(good, 0), 0.0, seeds=1) == (0.0, 0.0)


def test_the_seed_statistic_is_the_runs_top5_score():
    sample = episode_cell(0.5, 11, seeds=1, evaluations=8, episodes=10)[0]
    rates = sample.outcomes.mean(axis=1).tolist()
    assert sample.statistic() == pytest.approx(top5_score(rates))


def test_eval_records_with_and_without_per_episode_outcomes():
    stored = evaluation_sample(2, [{"episodes": 3, "success_rate": 2 / 3, "successes": [1, 0, 1]},
                                   {"episodes": 3, "success_rate": 1 / 3, "successes": [0, 0, 1]}])
    assert stored.paired and stored.episodes == 3 and stored.outcomes.tolist() == [[1, 0, 1], [0, 0, 1]]
    # written before outcomes were stored: the counts come back, with no episode order to pair on
    old = evaluation_sample(2, [{"episodes": 4, "success_rate": 0.75}, {"episodes": 4, "success_rate": 0.25}])
    assert not old.paired and old.outcomes.sum(axis=1).tolist() == [3, 1]
    assert old.statistic() == pytest.approx(top5_score([0.75, 0.25]))
    # evaluations of different sizes: resampled over seeds only
    mixed = evaluation_sample(2, [{"episodes": 4, "success_rate": 0.5}, {"episodes": 2, "success_rate": 1.0}])
    assert mixed.episodes is None and mixed.statistic() == pytest.approx(0.75)


def baseline_table(bc_p: float) -> AblationTable:
    return table_of({"ARP": episode_cell(0.6, 12), "None": episode_cell(0.1, 13), "BC baseline":
                     episode_cell(bc_p, 14)}, baselines=["BC baseline"])


def test_a_baseline_is_never_the_best_but_is_tested():
    # BC far ahead: ARP stays the best variant, yet it is not bold, since BC beats it beyond noise
    cells = baseline_table(0.95).cells()
    assert cells["ARP", TASK].best and not cells["BC baseline", TASK].best
    assert cells["BC baseline", TASK].tied is False and cells["BC baseline", TASK].ci[1] < 0
    assert not cells["ARP", TASK].bold
    # BC far behind: ARP beats every row, the baseline included
    cells = baseline_table(0.05).cells()
    assert cells["ARP", TASK].bold and cells["BC baseline", TASK].ci[0] > 0


def test_every_format_shows_the_ties_and_the_baseline():
    table = table_of({"ARP": episode_cell(0.6, 15), "+ IRH": episode_cell(0.59, 16), "None": episode_cell(0.1, 17),
                      "BC baseline": episode_cell(0.3, 18)}, baselines=["BC baseline"])
    cells = table.cells()
    assert cells["ARP", TASK].best and cells["+ IRH", TASK].tied and cells["None", TASK].tied is False

    md = render(table, "markdown").splitlines()
    rows = {line.split(" | ")[0][2:]: line for line in md if line.startswith("| ") and " | " in line}
    assert rows["ARP"].endswith(" † |") and rows["+ IRH"].endswith(" † |")
    assert "†" not in rows["None"] and "**" not in "\n".join(md[1:])  # md[0] is the bold title
    assert "*BC baseline*" in rows  # set apart: italic, after the variants
    assert "n = 3 × 20 (seeds × episodes per evaluation; top-5 score per seed)." in md
    assert any(line.startswith("† not distinguishable from the best") for line in md)
    assert "BC baseline: a baseline; never the best, but tested against it." in md

    parsed = {r["variant"]: r for r in csv.DictReader(io.StringIO(render(table, "csv")))}
    assert parsed["+ IRH"][f"{TASK} tied_with_best"] == "true" and parsed["None"][f"{TASK} tied_with_best"] == "false"
    assert float(parsed["None"][f"{TASK} ci_low"]) > 0 and parsed["ARP"][f"{TASK} ci_low"] == ""
    assert parsed["BC baseline"]["baseline"] == "true" and parsed["ARP"][f"{TASK} episodes"] == "20"

    doc = json.loads(render(table, "json"))
    by_label = {row["label"]: row for row in doc["rows"]}
    assert by_label["+ IRH"]["cells"][TASK]["tied_with_best"] is True
    assert by_label["BC baseline"]["baseline"] is True and doc["columns"][0]["best"] == "ARP"
    assert doc["columns"][0]["best_beyond_noise"] is False

    tex = render(table, "latex").splitlines()
    body = tex[tex.index(r"\midrule") + 1:tex.index(r"\bottomrule")]
    assert body[0].startswith("ARP & ") and body[0].endswith(r"$^\dagger$ \\")
    assert body[-2] == r"\midrule" and body[-1].startswith(r"\textit{BC baseline} & ")
    assert r"\textbf" not in "\n".join(tex)


def test_a_significant_best_is_bold_in_every_format():
    table = table_of({"good": episode_cell(0.9, 19), "bad": episode_cell(0.2, 20)})
    assert "| good | **" in render(table, "markdown")
    assert r"good & \textbf{" in render(table, "latex")
    doc = json.loads(render(table, "json"))
    assert doc["columns"][0]["best_beyond_noise"] is True
    assert doc["rows"][1]["cells"][TASK]["tied_with_best"] is False
