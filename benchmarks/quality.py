"""Meta-World success of the default ARP (FSQ + alignment + 2-step IRH) on the paper's protocol, as JSON.

For each task: 10 scripted demos, train on this CPU, 20 evaluation episodes on fresh object positions
every few policy epochs, score = mean of the top-5 success rates over training (the paper's
Meta-World protocol). Goal: at least the paper's Easy-group average (91.5%).

  python benchmarks/quality.py --quick        # one seed
  python benchmarks/quality.py --seeds 3 --tasks reach-v3 drawer-open-v3 button-press-topdown-v3
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from arpctl.cli import main as _arpctl_main

TASKS = ["reach-v3", "drawer-open-v3", "button-press-topdown-v3"]
PAPER_EASY = 0.915
# the plain behaviour-cloning baseline measured on this kind of machine (REFERENCE.md), seed 0
BC_BASELINE = {"reach-v3": 0.25, "drawer-open-v3": 0.95, "button-press-topdown-v3": 1.0}


def arpctl(argv: list[str]) -> int:
    """Run an arpctl command in-process; its stdout goes to stderr so ours stays one JSON document."""
    with contextlib.redirect_stdout(sys.stderr):
        return _arpctl_main(argv)


def run_cell(work: Path, task: str, seed: int, args) -> dict:
    data = work / f"data-{task}-{args.image_size}"
    if not (data / "meta" / "info.json").is_file():
        code = arpctl(["collect", "metaworld", "--task", task, "--episodes", str(args.demos), "--out", str(data),
                       "--image-size", str(args.image_size), "--no-progress"])
        if code:
            raise SystemExit(f"collect {task} failed ({code})")
    run = work / f"run-{task}-seed{seed}"
    start = time.monotonic()
    code = arpctl(["train", str(data), "--out", str(run), "--force", "--seed", str(seed), "--val-episodes", "0",
                   "--tokenizer-epochs", str(args.tokenizer_epochs), "--policy-epochs", str(args.policy_epochs),
                   "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
                   "--no-plot", *(["--no-progress"] if not args.progress else []), *args.extra])
    if code:
        raise SystemExit(f"train {task} seed {seed} failed ({code})")
    evals = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    rates = [e["success_rate"] for e in evals]
    return {"task": task, "seed": seed, "minutes": round((time.monotonic() - start) / 60, 2),
            "score_top5": statistics.mean(sorted(rates, reverse=True)[:5]), "last": rates[-1],
            "curve": rates, "run": str(run)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="one seed")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--image-size", type=int, default=64, help="camera resolution (64: the budget fits 15 minutes) [64]")
    p.add_argument("--tokenizer-epochs", type=int, default=100)
    p.add_argument("--policy-epochs", type=int, default=100)
    p.add_argument("--eval-every", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--work", help="folder for data and runs [a temporary folder]")
    p.add_argument("--progress", action="store_true", help="show the training progress bars")
    p.add_argument("extra", nargs="*", help="extra `arpctl train` flags (after --)")
    args = p.parse_args()
    seeds = 1 if args.quick else args.seeds
    work = Path(args.work or tempfile.mkdtemp(prefix="arpctl-quality-"))
    cells = [run_cell(work, task, seed, args) for task in args.tasks for seed in range(seeds)]
    for cell in cells:
        print(json.dumps(cell), file=sys.stderr)
    per_task = {t: statistics.mean(c["score_top5"] for c in cells if c["task"] == t) for t in args.tasks}
    average = statistics.mean(per_task.values())
    print(json.dumps({
        "benchmark": "quality", "seeds": seeds, "demos": args.demos, "image_size": args.image_size,
        "budget": {"tokenizer_epochs": args.tokenizer_epochs, "policy_epochs": args.policy_epochs,
                   "eval_every": args.eval_every, "eval_episodes": args.eval_episodes},
        "per_task_score_top5": per_task, "average": average, "goal": PAPER_EASY, "meets_goal": average >= PAPER_EASY,
        "bc_baseline_reference": BC_BASELINE, "cells": cells,
        "max_minutes_per_cell": max(c["minutes"] for c in cells)}, indent=2))


if __name__ == "__main__":
    main()
