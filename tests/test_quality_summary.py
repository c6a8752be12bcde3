"""benchmarks/quality.py: the --cells summary of cell records trained in separate runs (training nothing),
and which seeds a run trains."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import quality  # noqa: E402


def write_cell(folder: Path, policy: str, task: str, p: float, seed: int = 0, rng_seed: int = 0) -> Path:
    """A finished cell: its run's eval.jsonl (10 evaluations of 20 episodes at success rate ~p) and record."""
    run = folder / f"run-{policy}-{task}-seed{seed}"
    run.mkdir(parents=True)
    outcomes = (np.random.default_rng(rng_seed).random((10, 20)) < p).astype(int)
    rates = outcomes.mean(axis=1).tolist()
    (run / "eval.jsonl").write_text("".join(
        json.dumps({"epoch": 30 * (i + 1), "task": task, "episodes": 20, "success_rate": r,
                    "successes": row.tolist()}) + "\n" for i, (r, row) in enumerate(zip(rates, outcomes))))
    cell = {"policy": policy, "task": task, "seed": seed, "minutes": 1.0, "heldout": {"executed_l1": 0.1},
            "score_top5": float(np.mean(sorted(rates, reverse=True)[:5])), "curve": rates, "run": str(run)}
    record = folder / f"cell-{policy}-{task}-seed{seed}.json"
    record.write_text(json.dumps({"budget": {"extra": [policy]}, "cell": cell}))
    return record


def test_cells_of_separate_runs_give_the_benchmark_summary(tmp_path):
    records = [write_cell(tmp_path / "a", "arp", "reach-v3", 0.9, rng_seed=1),
               write_cell(tmp_path / "b", "bc", "reach-v3", 0.1, rng_seed=2),
               write_cell(tmp_path / "a", "arp", "assembly-v3", 0.5, rng_seed=3),
               write_cell(tmp_path / "b", "bc", "assembly-v3", 0.5, rng_seed=3)]
    out = quality.summarize_records([str(r) for r in records])
    cells = out["cells"]
    assert out["from_cells"] == 4 and [b["extra"] for b in out["budgets"]] == [["arp"], ["bc"], ["arp"], ["bc"]]
    # tasks in the benchmark's order, whatever the order of the files
    assert list(out["arp"]["per_task_score_top5"]) == ["reach-v3", "assembly-v3"]
    reach = out["arp_vs_bc"]["interval_per_task"]["reach-v3"]
    assert reach["beyond_noise"] and reach["interval_95"][0] > 0 and reach["episodes_only"]
    # the same episodes on both sides: a tie with a zero-width interval
    assert out["arp_vs_bc"]["interval_per_task"]["assembly-v3"]["interval_95"] == [0.0, 0.0]
    assert out["arp"]["average"] == pytest.approx(np.mean([c["score_top5"] for c in cells if c["policy"] == "arp"]))


def test_a_duplicate_a_missing_run_or_a_missing_task_is_a_one_line_error(tmp_path):
    first = write_cell(tmp_path / "a", "arp", "reach-v3", 0.5)
    again = write_cell(tmp_path / "b", "arp", "reach-v3", 0.5)
    with pytest.raises(SystemExit, match="arp/reach-v3/0 is also in"):
        quality.read_cells([str(first), str(again)])
    bc = write_cell(tmp_path / "c", "bc", "drawer-open-v3", 0.5)
    with pytest.raises(SystemExit, match="no record for arp drawer-open-v3, bc reach-v3"):
        quality.summarize_records([str(first), str(bc)])
    (tmp_path / "a" / "run-arp-reach-v3-seed0" / "eval.jsonl").unlink()
    with pytest.raises(SystemExit, match="has no eval.jsonl"):
        quality.read_cells([str(first)])
    (tmp_path / "junk.json").write_text("{}")
    with pytest.raises(SystemExit, match="junk.json: not a cell record"):
        quality.read_cells([str(tmp_path / "junk.json")])


def test_first_seed_adds_later_seeds_task_by_task():
    keys = quality.cell_keys(["reach-v3", "assembly-v3"], range(1, 3), ["arp", "bc"])
    assert keys == [("reach-v3", 1, "arp"), ("reach-v3", 1, "bc"), ("reach-v3", 2, "arp"), ("reach-v3", 2, "bc"),
                    ("assembly-v3", 1, "arp"), ("assembly-v3", 1, "bc"), ("assembly-v3", 2, "arp"),
                    ("assembly-v3", 2, "bc")]


def test_a_negative_first_seed_is_a_usage_error(tmp_path):
    done = subprocess.run([sys.executable, str(Path(quality.__file__)), "--first-seed", "-1", "--work", str(tmp_path)],
                          capture_output=True, text=True)
    assert done.returncode == 2 and "--first-seed must be >= 0" in done.stderr
