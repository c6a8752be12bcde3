"""Meta-World success of the default ARP and of the plain BC baseline, same data, same protocol, as JSON.

For each task: 10 scripted demos; ARP (FSQ + alignment + 2-step IRH) and `--policy bc` (the same
observation encoder, a chunk regressed directly) train on this CPU with the same Stage II budget and
are evaluated on the same fresh object positions: 20 episodes every few policy epochs, score = mean of
the top-5 success rates over training (the paper's Meta-World protocol). Each run is also scored
offline on held-out demos (fresh positions, the same expert): the action error of its chunks and,
for ARP, its token accuracy, a generalisation signal with far less noise than 20 episodes.
Goals: ARP beats BC on every task, by 10 points on average; the paper's Easy (91.5%) and Hard
(65.8%) group averages.

  python benchmarks/quality.py --quick        # one seed, the five dev tasks
  python benchmarks/quality.py --seeds 3 --tasks reach-v3 drawer-open-v3 --policies arp
  python benchmarks/quality.py --quick --tasks drawer-open-v3 -- --token-noise 0.2   # a train flag
  python benchmarks/quality.py --quick --jobs 2 --work W     # two cells at a time, one thread each
  python benchmarks/quality.py --first-seed 1 --seeds 2 --work W2   # seeds 1-2 beside a --quick run's seed 0
  python benchmarks/quality.py --cells W/cell-*.json V/cell-arp-reach-v3-seed0.json   # summary only

With `--work W` a finished cell leaves `W/cell-POLICY-TASK-seedN.json`, and a later run with the same
W and budget reads it instead of training again, so an interrupted benchmark picks up where it stopped.
With `-- --tokenizer-from W0/run-arp-T-seed0` (Stage II on an earlier run's tokenizer) W may be a new folder:
the same demos collected again are the same dataset (a dataset's fingerprint leaves out when it was written).
`--cells` prints the same summary from cell records alone (cells of different runs, e.g. ones trained one
task at a time with their own `-- ...` flags), training nothing; each record's run folder must still exist.
"""

from __future__ import annotations

import argparse
import contextlib
import concurrent.futures
import io
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from arpctl.ablate.cells import BUDGETS, PAPER_EVALUATIONS
from arpctl.ablate.significance import centred_interval, episode_sample, replicates
from arpctl.cli import main as _arpctl_main
from arpctl.util.jsonl import read_jsonl

# the dev tasks: three Easy, one Medium, one Hard (REFERENCE.md's groups)
TASKS = ["reach-v3", "drawer-open-v3", "button-press-topdown-v3", "sweep-into-v3", "assembly-v3"]
GROUP = {"reach-v3": "easy", "drawer-open-v3": "easy", "button-press-topdown-v3": "easy",
         "sweep-into-v3": "medium", "assembly-v3": "hard"}
PAPER = {"easy": 0.915, "medium": 0.713, "hard": 0.658}
# an external plain behaviour-cloning CNN measured on this kind of machine (REFERENCE.md), seed 0:
# the in-tree baseline (--policy bc) should at least match it
BC_REFERENCE = {"reach-v3": 0.25, "drawer-open-v3": 0.95, "button-press-topdown-v3": 1.0}
DEFAULT_CAMERAS = ["corner2"]  # QueST's and LeRobot's Meta-World view


def arpctl(argv: list[str]) -> int:
    """Run an arpctl command in-process; its stdout goes to stderr so ours stays one JSON document."""
    with contextlib.redirect_stdout(sys.stderr):
        return _arpctl_main(argv)


# held-out demos start far from the training demos' seeds (0, 1, ...) and from evaluation's (100,000+)
HELDOUT_SEED = 50_000


def collect(data: Path, task: str, episodes: int, seed: int, args, action_noise: float = 0.0) -> None:
    if (data / "meta" / "info.json").is_file():
        return
    code = arpctl(["collect", "metaworld", "--task", task, "--episodes", str(episodes), "--out", str(data),
                   "--image-size", str(args.image_size), "--seed", str(seed), "--action-noise", str(action_noise),
                   "--camera", ",".join(args.camera), "--no-progress"])
    if code:
        raise SystemExit(f"collect {task} failed ({code})")


def heldout_scores(run: Path, data: Path) -> dict:
    """`arpctl eval RUN --dataset D --all-episodes`: chunk L1 before/after refinement, token accuracy."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = _arpctl_main(["eval", str(run), "--dataset", str(data), "--all-episodes", "--no-progress"])
    if code:
        raise SystemExit(f"offline eval of {run} failed ({code})")
    doc = json.loads(out.getvalue())
    return {key: round(doc[key], 4) for key in ("base_l1", "refined_l1", "executed_l1", "token_acc") if key in doc}


def views(args) -> str:
    """The folder-name part of the cameras: none for the one default camera, as before."""
    return "" if args.camera == DEFAULT_CAMERAS else "-" + "+".join(args.camera)


def train_data(work: Path, task: str, args) -> Path:
    noisy = f"-noise{args.action_noise:g}" if args.action_noise else ""
    return work / f"data-{task}-{args.image_size}{views(args)}{noisy}"


def heldout_data(work: Path, task: str, args) -> Path:
    return work / f"heldout-{task}-{args.image_size}{views(args)}"


def collect_all(work: Path, tasks: list[str], args) -> None:
    """Every task's demos before any cell trains, so parallel cells never collect the same folder."""
    for task in tasks:
        collect(train_data(work, task, args), task, args.demos, 0, args, args.action_noise)
        if args.heldout_demos:
            # always the expert's own, no noise
            collect(heldout_data(work, task, args), task, args.heldout_demos, HELDOUT_SEED, args)


def budget(args) -> dict:
    cameras = {} if args.camera == DEFAULT_CAMERAS else {"cameras": args.camera}  # older records match
    return {"tokenizer_epochs": args.tokenizer_epochs, "policy_epochs": args.policy_epochs,
            "eval_every": args.eval_every, "eval_episodes": args.eval_episodes, "extra": args.extra,
            "demos": args.demos, "image_size": args.image_size, "action_noise": args.action_noise,
            "heldout_demos": args.heldout_demos, **cameras}


def cell_record(work: Path, task: str, seed: int, policy: str) -> Path:
    return work / f"cell-{policy}-{task}-seed{seed}.json"


def finished_cell(work: Path, task: str, seed: int, policy: str, args) -> dict | None:
    """A cell an earlier run of this benchmark finished in `work` with the same budget, else None."""
    path = cell_record(work, task, seed, policy)
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    return doc["cell"] if doc.get("budget") == budget(args) else None


def run_cell(work: Path, task: str, seed: int, policy: str, args) -> dict:
    data = train_data(work, task, args)
    run = work / f"run-{policy}-{task}-seed{seed}"
    start = time.monotonic()
    code = arpctl(["train", str(data), "--out", str(run), "--force", "--policy", policy,
                   "--seed", str(seed), "--val-episodes", "0",
                   "--tokenizer-epochs", str(args.tokenizer_epochs), "--policy-epochs", str(args.policy_epochs),
                   "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
                   "--no-plot", *(["--no-progress"] if not args.progress else []),
                   # with --jobs the cells share the cores out: no evaluation process beside each (CHANGELOG)
                   *(["--threads", str(args.cell_threads), "--eval-async", "off"] if args.cell_threads else []),
                   *args.extra])
    if code:
        raise SystemExit(f"train {policy} {task} seed {seed} failed ({code})")
    evals = read_jsonl(run / "eval.jsonl")
    rates = [e["success_rate"] for e in evals]
    seconds = time.monotonic() - start
    heldout = heldout_scores(run, heldout_data(work, task, args)) if args.heldout_demos else {}
    cell = {"policy": policy, "task": task, "seed": seed, "minutes": round(seconds / 60, 2),
            "profile_s": profile(run, seconds), "heldout": heldout,
            "score_top5": round(statistics.mean(sorted(rates, reverse=True)[:5]), 4), "last": rates[-1],
            "curve": rates, "run": str(run)}
    record = cell_record(work, task, seed, policy)
    record.with_suffix(".tmp").write_text(json.dumps({"budget": budget(args), "cell": cell}))
    record.with_suffix(".tmp").replace(record)  # only a finished cell leaves a record
    print(json.dumps(cell), file=sys.stderr)
    return cell


def cell_keys(tasks: list[str], seeds: range, policies: list[str]) -> list[tuple[str, int, str]]:
    """(task, seed, policy) in training order: task by task, each seed's policies side by side."""
    return [(task, seed, policy) for task in tasks for seed in seeds for policy in policies]


def run_cells(work: Path, keys: list[tuple[str, int, str]], args) -> list[dict]:
    """Every (task, seed, policy) cell, `args.jobs` at a time, in the order given; finished ones are read."""
    done = {key: finished_cell(work, *key, args) for key in keys}
    todo = [key for key in keys if done[key] is None]
    if args.jobs <= 1:
        for key in todo:
            done[key] = run_cell(work, *key, args)
        return [done[key] for key in keys]
    # spawned workers (not forked: torch and the renderer hold threads); each cell trains on its share
    # of the cores (torch's default would give every worker all of them)
    args.cell_threads = max(1, (os.cpu_count() or 1) // args.jobs)
    with concurrent.futures.ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {key: pool.submit(run_cell, work, *key, args) for key in todo}
        for key, future in futures.items():
            done[key] = future.result()
    return [done[key] for key in keys]


def profile(run: Path, seconds: float) -> dict:
    """Where a cell's wall time went: each stage's training epochs, and the rest (mostly evaluation).

    Epochs copied from the run a `-- --tokenizer-from` names (`copied_from`) took none of it."""
    records = read_jsonl(run / "metrics.jsonl")
    stages = {stage: round(sum(r["time_s"] for r in records if r.get("stage") == stage and "copied_from" not in r), 1)
              for stage in ("tokenizer", "policy")}
    return {"stage1_train": stages["tokenizer"], "stage2_train": stages["policy"],
            "evaluation_and_other": round(seconds - sum(stages.values()), 1)}


def gain_interval(arp: list[dict], bc: list[dict]) -> dict:
    """ARP - BC on one task, in points: the 95% interval of the paired bootstrap `ablate` tables use.

    Both policies of a seed meet the same evaluation episodes, so the draws are shared. With two
    seeds or more it resamples seeds and episodes; with one, episodes only (the trained runs held
    fixed), which is blind to the noise between training seeds and says so (`episodes_only`).
    """
    def samples(cells):
        return [episode_sample(c["seed"], [e["successes"] for e in read_jsonl(Path(c["run"]) / "eval.jsonl")])
                for c in cells]

    seeds = min(len(arp), len(bc))
    observed = statistics.mean(c["score_top5"] for c in arp) - statistics.mean(c["score_top5"] for c in bc)
    low, high = centred_interval(replicates(samples(arp), 0) - replicates(samples(bc), 0), observed, seeds)
    return {"points": round(100 * observed, 1) + 0.0, "interval_95": [round(100 * low, 1), round(100 * high, 1)],
            "beyond_noise": low > 0 or high < 0, "episodes_only": seeds < 2}


def summarize(cells: list[dict], tasks: list[str], policies: list[str]) -> dict:
    """Per policy: the mean top-5 score per task and per difficulty group; ARP against BC."""
    out: dict = {}
    for policy in policies:
        mine = [c for c in cells if c["policy"] == policy]
        per_task = {t: statistics.mean(c["score_top5"] for c in mine if c["task"] == t) for t in tasks}
        groups = {g: statistics.mean(v for t, v in per_task.items() if GROUP.get(t) == g)
                  for g in PAPER if any(GROUP.get(t) == g for t in per_task)}
        # the error of the actions acted on: comparable across policies whose chunks differ in length
        heldout = {t: statistics.mean(c["heldout"]["executed_l1"] for c in mine if c["task"] == t)
                   for t in tasks if all(c["heldout"] for c in mine if c["task"] == t)}
        out[policy] = {"per_task_score_top5": per_task, "average": statistics.mean(per_task.values()),
                       "per_task_heldout_executed_l1": heldout,
                       "groups": groups,
                       "meets_paper": {g: v >= PAPER[g] for g, v in groups.items()}}
    if "arp" in out and "bc" in out:
        arp, bc = out["arp"]["per_task_score_top5"], out["bc"]["per_task_score_top5"]
        out["arp_vs_bc"] = {"points_per_task": {t: round(100 * (arp[t] - bc[t]), 1) + 0.0 for t in tasks},
                            "points_average": round(100 * (out["arp"]["average"] - out["bc"]["average"]), 1),
                            "ratio_average": (out["arp"]["average"] / out["bc"]["average"]
                                              if out["bc"]["average"] else None),
                            "beats_on_every_task": all(arp[t] > bc[t] for t in tasks),
                            "interval_per_task": {t: gain_interval(*[[c for c in cells if c["policy"] == p
                                                                      and c["task"] == t] for p in ("arp", "bc")])
                                                  for t in tasks}}
    return out


def read_cells(paths: list[str]) -> tuple[list[dict], list[dict]]:
    """Cell records and their budgets; a missing or foreign file, or a duplicate cell, is a one-line error."""
    cells, budgets, seen = [], [], {}
    for path in map(Path, paths):
        try:
            doc = json.loads(path.read_text())
            cell, cell_budget = doc["cell"], doc["budget"]
            key = (cell["policy"], cell["task"], cell["seed"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"--cells {path}: not a cell record of this benchmark ({exc})") from None
        if key in seen:
            raise SystemExit(f"--cells {path}: {'/'.join(map(str, key))} is also in {seen[key]}")
        if not (Path(cell["run"]) / "eval.jsonl").is_file():
            raise SystemExit(f"--cells {path}: its run {cell['run']} has no eval.jsonl (moved or removed?)")
        seen[key] = path
        cells.append(cell)
        budgets.append({"cell": str(path), **cell_budget})
    return cells, budgets


def summarize_records(paths: list[str]) -> dict:
    cells, budgets = read_cells(paths)
    tasks = [t for t in TASKS if any(c["task"] == t for c in cells)]
    tasks += sorted({c["task"] for c in cells} - set(tasks))
    policies = [p for p in ("arp", "bc") if any(c["policy"] == p for c in cells)]
    missing = [f"{p} {t}" for p in policies for t in tasks if not any(c["policy"] == p and c["task"] == t
                                                                      for c in cells)]
    if missing:
        raise SystemExit(f"--cells: no record for {', '.join(missing)} (every policy needs every task)")
    return {"benchmark": "quality", "from_cells": len(cells), "budgets": budgets,
            **summarize(cells, tasks, policies), "paper": PAPER, "bc_reference": BC_REFERENCE,
            "cells": cells, "max_minutes_per_cell": max(c["minutes"] for c in cells)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="one seed")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0,
                   help="the first training seed: `--first-seed 1 --seeds 2` adds seeds 1-2 to a seed-0 run [0]")
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--policies", nargs="+", default=["arp", "bc"], choices=["arp", "bc"])
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--heldout-demos", type=int, default=10, help="demos for the offline score (0: none) [10]")
    p.add_argument("--image-size", type=int, default=64, help="camera resolution [64]")
    p.add_argument("--camera", action="append", default=None,
                   help="a camera the demos record (repeat for several views) [corner2]")
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="collect the training demos with this action noise (collect --action-noise) [0]")
    paper = BUDGETS["paper"]   # train's defaults, as `ablate --budget paper` runs them
    p.add_argument("--tokenizer-epochs", type=int, default=paper["tokenizer_epochs"])
    p.add_argument("--policy-epochs", type=int, default=paper["policy_epochs"])
    p.add_argument("--eval-every", type=int, default=paper["eval_every"],
                   help=f"{PAPER_EVALUATIONS} evaluations over the {paper['policy_epochs']} epochs "
                        f"[{paper['eval_every']}]")
    p.add_argument("--eval-episodes", type=int, default=paper["eval_episodes"])
    p.add_argument("--work", help="folder for data and runs [a temporary folder]")
    p.add_argument("--jobs", type=int, default=1,
                   help="cells trained at once, in worker processes sharing the cores [1]")
    p.add_argument("--progress", action="store_true", help="show the training progress bars")
    p.add_argument("--cells", nargs="+", metavar="CELL_JSON",
                   help="summarise these cell records (W/cell-*.json) instead of training")
    p.add_argument("extra", nargs="*", help="extra `arpctl train` flags (after --)")
    args = p.parse_args()
    if args.cells:
        print(json.dumps(summarize_records(args.cells), indent=2))
        return
    seeds = 1 if args.quick else args.seeds
    args.camera = list(dict.fromkeys(args.camera or DEFAULT_CAMERAS))
    if args.jobs < 1:
        p.error(f"--jobs must be at least 1, got {args.jobs}")
    if args.first_seed < 0 or seeds < 1:
        p.error(f"--first-seed must be >= 0 and --seeds >= 1, got {args.first_seed} and {seeds}")
    work = Path(args.work or tempfile.mkdtemp(prefix="arpctl-quality-"))
    collect_all(work, args.tasks, args)
    keys = cell_keys(args.tasks, range(args.first_seed, args.first_seed + seeds), args.policies)
    args.cell_threads = 0  # train's default; set per worker by --jobs
    cells = run_cells(work, keys, args)
    print(json.dumps({
        "benchmark": "quality", "seeds": seeds, "first_seed": args.first_seed, "demos": args.demos,
        "image_size": args.image_size, "cameras": args.camera,
        "action_noise": args.action_noise, "jobs": args.jobs, "work": str(work),
        "budget": budget(args),
        **summarize(cells, args.tasks, args.policies), "paper": PAPER, "bc_reference": BC_REFERENCE,
        "cells": cells, "max_minutes_per_cell": max(c["minutes"] for c in cells)}, indent=2))


if __name__ == "__main__":
    main()
