"""`arpctl ablate` end to end: a tiny real grid (2 variants x 2 seeds, real Meta-World evaluation)."""

import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from arpctl.cli import main
from mw_fixtures import TASK, TINY_SET

SPEC = """
title = "Tiny head ablation"
caption = "Two heads on one Stage I."
marker_columns = []

[metric]
key = "success_rate"
label = "Success Rate"
unit = "%"
higher_is_better = true

[[variants]]
name = "mlp"
label = "MLP"
args = ["--head", "mlp"]

[[variants]]
name = "irh"
label = "IRH"
args = ["--head", "irh"]
default = true
"""


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "tiny.toml"
    path.write_text(SPEC)
    return path


def ablate_args(spec, out, *extra):
    return ["ablate", str(spec), "--task", TASK, "--episodes", "2", "--image-size", "32", "--seeds", "2",
            "--out", str(out), "--tokenizer-epochs", "1", "--policy-epochs", "1", "--eval-every", "1",
            "--eval-episodes", "1", "--no-progress", *TINY_SET, *extra]


def model_files(root: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in sorted(root.glob("cells/**/model.safetensors"))}


def test_tiny_ablation_runs_and_rerun_reuses_cells(spec, tmp_path, capsys):
    out = tmp_path / "abl"
    assert main(ablate_args(spec, out, "--jobs", "2", "--format", "json")) == 0
    table = json.loads(capsys.readouterr().out)
    rows = {row["label"]: row for row in table["rows"]}
    assert list(rows) == ["MLP", "IRH"]
    for row in rows.values():
        cell = row["cells"][TASK]
        assert cell["n"] == 2 and all(0.0 <= v <= 1.0 for v in cell["values"])
    # the second variant reused the first one's Stage I, per seed
    for seed in (0, 1):
        cfg = json.loads((out / "cells" / TASK / "irh" / f"seed-{seed}" / "config.json").read_text())
        assert cfg["config"]["head"]["name"] == "irh"
        # two cells share the cores: one thread each, and no evaluation process beside each
        assert cfg["config"]["train"]["threads"] == max(1, (os.cpu_count() or 1) // 2)
        assert cfg["config"]["train"]["eval_async"] == "off"
    before = model_files(out)
    assert len(before) == 4 * 2  # 4 cells x (tokenizer + policy)

    assert main(ablate_args(spec, out, "--jobs", "2", "--format", "json")) == 0
    assert json.loads(capsys.readouterr().out) == table
    assert model_files(out) == before  # nothing was trained again
    assert table["columns"][0]["best"] in ("MLP", "IRH")
    assert all(row["cells"][TASK]["episodes"] == 1 for row in table["rows"])  # n = 2 seeds x 1 episode

    # a BC baseline added to the finished ablation: only its cells train, on the same seeds and evaluation
    assert main(ablate_args(spec, out, "--jobs", "2", "--format", "json", "--baseline", "bc")) == 0
    with_bc = json.loads(capsys.readouterr().out)
    assert [row["label"] for row in with_bc["rows"]] == ["MLP", "IRH", "BC baseline"]
    assert with_bc["rows"][:2] == table["rows"][:2]  # the variants' cells and tests are unchanged
    bc = with_bc["rows"][2]
    assert bc["baseline"] is True and bc["cells"][TASK]["n"] == 2 and not bc["cells"][TASK]["best"]
    assert isinstance(bc["cells"][TASK]["tied_with_best"], bool)
    assert with_bc["columns"][0]["best"] == table["columns"][0]["best"]  # never the best itself
    for seed in (0, 1):
        bc_run = out / "cells" / TASK / "baseline-bc" / f"seed-{seed}"
        cfg = json.loads((bc_run / "config.json").read_text())["config"]
        assert cfg["policy"] == "bc" and cfg["train"]["seed"] == seed and cfg["train"]["eval_episodes"] == 1
        evals = [json.loads(line) for line in (bc_run / "eval.jsonl").read_text().splitlines()]
        assert evals and all(len(e["successes"]) == 1 for e in evals)
    assert {p: t for p, t in model_files(out).items() if "baseline-bc" not in p.parts} == before

    # markdown: the table, then each row's difference to the best (one line per column)
    assert main(["ablate", "table", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.index("| MLP") < text.index("Best - row, 95% bootstrap interval (percentage points)")
    assert f"  {TASK}: best " in text and "BC baseline" in text.split("Best - row")[1]

    # the stored plan keeps the baseline; --plan lists its cells, with no Stage I to wait for
    assert main(ablate_args(spec, out, "--plan")) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    bc_lines = [line for line in lines if line["cell"].startswith(f"{TASK}/baseline-bc/")]
    assert len(lines) == 7 and lines[0]["cell"] == "prepare" and lines[0]["finished"] and len(bc_lines) == 2
    assert all(line["wave"] == 1 and line["finished"] and "--policy bc" in line["command"] for line in bc_lines)

    # another budget in the same folder is refused instead of mixing results
    assert main(ablate_args(spec, out, "--policy-epochs", "3")) == 2


def test_plan_lines_run_as_printed(spec, tmp_path, capsys):
    out = tmp_path / "planned"
    assert main(ablate_args(spec, out, "--plan")) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert not out.exists()  # --plan runs nothing: no demos collected, no folder written
    assert [line["wave"] for line in lines] == [0, 1, 2, 1, 2] and lines[0]["cell"] == "prepare"
    assert all(line["finished"] is False for line in lines)
    for line in lines[1:]:  # each budget flag once, with the override's value, not the budget's too
        words = line["command"].split()
        for flag, value in (("--tokenizer-epochs", "1"), ("--policy-epochs", "1"), ("--eval-every", "1"),
                            ("--eval-episodes", "1")):
            assert words.count(flag) == 1 and words[words.index(flag) + 1] == value, (flag, line["command"])

    # one thread per child: on a loaded machine, torch's default thread pool can stall for minutes
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", OMP_NUM_THREADS="1")

    def run_wave(wave):
        for line in lines:
            if line["wave"] == wave:
                done = subprocess.run(["bash", "-c", line["command"]], env=env, capture_output=True, text=True,
                                      timeout=600)
                assert done.returncode == 0, done.stderr[-2000:]

    run_wave(0)  # the folder and its demos, no training
    assert (out / "data" / TASK / "meta" / "info.json").is_file() and not (out / "cells").exists()
    # before any cell ran, the table shows every cell as missing, never as zero
    assert main(["ablate", "table", str(out), "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert len(rows) == 2
    assert all(row[f"{TASK} mean"] == "" and row[f"{TASK} n"] == "0" for row in rows)
    assert main(ablate_args(spec, out, "--plan")) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])["finished"] is True
    run_wave(1)
    run_wave(2)
    assert main(["ablate", "table", str(out), "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert [r["variant"] for r in rows] == ["MLP", "IRH"]
    assert all(row[f"{TASK} n"] == "2" and 0 <= float(row[f"{TASK} mean"]) <= 1 for row in rows)


def test_offline_ablation_on_a_dataset_reports_action_error(spec, tmp_path, capsys):
    from mw_fixtures import collect_demos

    demos = collect_demos(tmp_path, episodes=3)
    out = tmp_path / "offline"
    args = ["ablate", str(spec), "--dataset", str(demos), "--offline", "--seeds", "1", "--out", str(out),
            "--tokenizer-epochs", "1", "--policy-epochs", "1", "--no-progress", *TINY_SET, "--format", "json"]
    # scored offline, a cell has no simulator: its command carries no evaluation flags, even when asked
    assert main([*args, "--eval-every", "1", "--eval-episodes", "1", "--plan"]) == 0
    commands = [json.loads(line)["command"] for line in capsys.readouterr().out.splitlines()[1:]]
    assert commands and all("--policy-epochs 1" in c for c in commands)
    assert not any(flag in c for c in commands for flag in ("--eval-every", "--eval-episodes", "--eval-task"))
    assert main(args) == 0
    table = json.loads(capsys.readouterr().out)
    assert "lower is better" in table["caption"]
    for row in table["rows"]:
        cell = row["cells"][demos.name]
        assert cell["n"] == 1 and cell["mean"] > 0  # an L1 error on the held-out episode
    offline = json.loads((out / "cells" / demos.name / "irh" / "seed-0" / "offline.json").read_text())
    assert offline["episodes"] == [2] and offline["refined_l1"] == pytest.approx(
        table["rows"][1]["cells"][demos.name]["mean"])


def test_an_unknown_baseline_is_a_usage_error(spec, tmp_path, capsys):
    out = tmp_path / "bad"
    assert main(ablate_args(spec, out, "--baseline", "dagger")) == 2
    assert "--baseline: unknown baseline 'dagger' (expected one of bc)" in capsys.readouterr().err
    assert not out.exists()  # refused before anything was collected or written
    assert main(["ablate", "table", str(out), "--baseline", "bc"]) == 2


def test_the_paper_budget_is_trains_default_budget():
    from arpctl.ablate.cells import BUDGETS, PAPER_EVALUATIONS
    from arpctl.config import TrainConfig
    paper, defaults = BUDGETS["paper"], TrainConfig()
    assert (paper["tokenizer_epochs"], paper["policy_epochs"], paper["eval_episodes"]) == \
        (defaults.tokenizer_epochs, defaults.policy_epochs, defaults.eval_episodes)
    assert paper["policy_epochs"] // paper["eval_every"] == PAPER_EVALUATIONS
