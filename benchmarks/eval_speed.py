"""What `--eval-workers` buys a quality cell's evaluations on this machine. Prints JSON.

Rolls a trained run out with `arpctl eval` (`--episodes` episodes, one evaluation seed) for each
worker count, with `--copies` evaluations at a time (2: the two cells `benchmarks/quality.py --jobs 2`
trains side by side), each planning on one torch thread as a cell's in-training evaluation does
(`--threads 1`). Per worker count: the wall time of the whole round, the CPU seconds of every process
it ran, and how its per-episode records compare with the serial (0 workers) ones: the same
successes, and the largest difference in return (a batched plan rounds its floats differently from
a plan of one, so a trajectory can drift in the last digits); ratios are against 0 workers measured
in the same run.

  python benchmarks/eval_speed.py RUN [--task T] [--episodes 20] [--workers 0 2 4] [--copies 2]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def episodes_of(stdout: str) -> list[dict]:
    """The per-episode records (`arpctl eval` prints them one a line, then a summary line)."""
    lines = [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]
    return [r for r in lines if not r.get("summary")]


def one_round(args: argparse.Namespace, workers: int) -> dict:
    command = [sys.executable, "-m", "arpctl", "eval", args.run, "--episodes", str(args.episodes),
               "--seed", str(args.seed), "--eval-workers", str(workers), "--no-progress"]
    if args.task:
        command += ["--task", args.task]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # one planning thread, as a cell's --threads 1
    cpu0, start = children_cpu_s(), time.perf_counter()
    procs = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(args.copies)]
    outputs = [p.communicate() for p in procs]
    wall, cpu = time.perf_counter() - start, children_cpu_s() - cpu0
    for proc, (_, err) in zip(procs, outputs):
        if proc.returncode != 0:
            raise SystemExit(f"arpctl eval --eval-workers {workers} failed (exit {proc.returncode}): "
                             f"{err.strip().splitlines()[-1] if err.strip() else 'no message'}")
    records = [episodes_of(out) for out, _ in outputs]
    return {"workers": workers, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
            "episodes_per_wall_minute": round(60 * args.copies * args.episodes / wall, 1),
            "success_rate": sum(r["success"] for r in records[0]) / len(records[0]), "records": records[0]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a finished `arpctl train` run folder")
    p.add_argument("--task", help="Meta-World task [the run's]")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2, 4])
    p.add_argument("--copies", type=int, default=2, help="evaluations running side by side [2]")
    args = p.parse_args()
    for name in ("episodes", "copies"):
        if getattr(args, name) < 1:
            p.error(f"--{name}: expected at least 1, got {getattr(args, name)}")
    if 0 not in args.workers:
        args.workers = [0, *args.workers]  # the serial round is the baseline of every ratio
    rounds = [one_round(args, w) for w in args.workers]
    serial = next(r for r in rounds if r["workers"] == 0)
    for r in rounds:
        r["wall_vs_serial"] = round(r["wall_s"] / serial["wall_s"], 3)
        r["cpu_vs_serial"] = round(r["cpu_s"] / serial["cpu_s"], 3)
        r["same_successes_as_serial"] = [e["success"] for e in r["records"]] == [e["success"] for e in serial["records"]]
        r["max_return_difference"] = round(max(abs(e["return"] - s["return"])
                                               for e, s in zip(r["records"], serial["records"])), 4)
    print(json.dumps({"benchmark": "eval_speed", "run": args.run, "task": args.task, "episodes": args.episodes,
                      "seed": args.seed, "copies": args.copies,
                      "rounds": [{k: v for k, v in r.items() if k != "records"} for r in rounds]}, indent=2))


if __name__ == "__main__":
    main()
