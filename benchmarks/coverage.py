"""Does a policy succeed where its demos were, and fail where none was? As JSON.

With 10 demos a policy has seen 10 layouts (where the objects and the goal were put at reset). This
reads a trained run's evaluations (its eval.jsonl: which evaluation episodes succeeded), puts each
evaluation episode's layout beside the demos' (the same Meta-World resets, from the seeds its
dataset's provenance lists), and relates success to the distance from the episode's object, second
object and goal to the nearest demo's:

- per run and pooled over the runs of a task: the correlation of an episode's success rate (over the
  run's evaluations) with that distance, and the success rate in each third of the episodes by it;
- only the parts that reset moves (the others, a fixed goal, are left out).

  python benchmarks/coverage.py RUN [RUN ...] [--dataset DATA]

A run trained with `--eval-task` on `arpctl collect` demos is what it reads (`arpctl train`, `ablate`
and `benchmarks/quality.py` all write one). `--dataset` names the demos when the run's folder has moved.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from arpctl.evaluate.rollout import episode_seed  # noqa: E402
from arpctl.train.run_folder import EVAL_FILE  # noqa: E402
from arpctl.util.errors import ArpctlError  # noqa: E402
from arpctl.util.jsonl import read_jsonl  # noqa: E402

# the parts of Meta-World's 39-d observation that a reset places
PARTS = {"object": slice(4, 7), "object2": slice(11, 14), "goal": slice(36, 39)}
MOVED = 1e-3  # metres: a part whose position spreads less over the layouts is fixed


def nearest_distance(points: np.ndarray, references: np.ndarray) -> np.ndarray:
    """(N, 3), (M, 3) -> (N,): each point's distance to its nearest reference."""
    return np.linalg.norm(points[:, None, :] - references[None, :, :], axis=-1).min(axis=1)


def thirds(distance: np.ndarray, success: np.ndarray) -> list[dict]:
    """The episodes split into three equal groups by distance (nearest first), each with its success rate."""
    order = np.argsort(distance, kind="stable")
    return [{"from_cm": round(100 * float(distance[g].min()), 1), "to_cm": round(100 * float(distance[g].max()), 1),
             "episodes": int(g.size), "success": round(100 * float(success[g].mean()), 1)}
            for g in np.array_split(order, 3) if g.size]


def relation(distance: np.ndarray, success: np.ndarray) -> dict:
    """How success (per episode, in [0, 1]) goes with distance: correlation and success by thirds."""
    varied = distance.std() > 0 and success.std() > 0
    return {"correlation": round(float(np.corrcoef(distance, success)[0, 1]), 3) if varied else None,
            "thirds": thirds(distance, success)}


def run_evaluations(run: Path, dataset: Path | None) -> dict:
    """What coverage needs from a run folder: its task, demos, training seed and per-episode successes."""
    config_file = run / "config.json"
    if not config_file.is_file():
        raise ArpctlError(f"{run}: no config.json (expected an `arpctl train` run folder)")
    saved = json.loads(config_file.read_text())
    seed = saved.get("config", {}).get("train", {}).get("seed")
    if not isinstance(seed, int) or not (dataset or saved.get("dataset")):
        raise ArpctlError(f"{config_file}: expected `dataset` and `config.train.seed` (an `arpctl train` run)")
    data = Path(dataset or saved["dataset"])
    provenance_file = data / "meta" / "arpctl_provenance.json"
    if not provenance_file.is_file():
        raise ArpctlError(f"{provenance_file}: missing (expected demos written by `arpctl collect`; "
                          "--dataset names them when the run's dataset has moved)")
    provenance = json.loads(provenance_file.read_text())
    if provenance.get("source") != "metaworld":
        raise ArpctlError(f"{provenance_file}: source {provenance.get('source')!r}, expected 'metaworld'")
    records = [r for r in read_jsonl(run / EVAL_FILE) if "successes" in r]
    if not records:
        raise ArpctlError(f"{run / EVAL_FILE}: no evaluation with per-episode successes (train with --eval-task)")
    task = records[0]["task"]
    if task not in provenance["seeds"]:
        raise ArpctlError(f"{provenance_file}: no demos of {task!r} (has {', '.join(provenance['seeds'])})")
    rows = [r["successes"] for r in records if r["task"] == task]
    counts = sorted({len(row) for row in rows})
    if len(counts) > 1:
        raise ArpctlError(f"{run / EVAL_FILE}: evaluations of {task} with different episode counts "
                          f"({counts}); expected one count")
    return {"task": task, "demo_seeds": provenance["seeds"][task], "seed": seed,
            "successes": np.array(rows, dtype=float)}


def layouts(task: str, seeds: list[int]) -> dict[str, np.ndarray]:
    """Each part's position after reset(seed), for every seed: {part: (len(seeds), 3)}."""
    from arpctl.envs.metaworld import MetaWorldEnv

    with MetaWorldEnv(task, image_size=32) as env:
        raws = np.stack([env.reset(seed=s)["raw"] for s in seeds])
    return {part: raws[:, where] for part, where in PARTS.items()}


def coverage(runs: list[Path], dataset: Path | None) -> dict:
    by_task: dict[str, list] = {}
    report = {"benchmark": "coverage", "runs": []}
    for run in runs:
        ev = run_evaluations(run, dataset)
        episodes = ev["successes"].shape[1]
        demos = layouts(ev["task"], ev["demo_seeds"])
        episode_layouts = layouts(ev["task"], [episode_seed(ev["seed"], i) for i in range(episodes)])
        success = ev["successes"].mean(axis=0)
        moved = [p for p in PARTS if np.concatenate([demos[p], episode_layouts[p]]).std(axis=0).max() > MOVED]
        distances = {p: nearest_distance(episode_layouts[p], demos[p]) for p in moved}
        report["runs"].append({"run": str(run), "task": ev["task"], "demos": len(ev["demo_seeds"]),
                               "evaluations": int(ev["successes"].shape[0]), "episodes": episodes,
                               "mean_success": round(100 * float(success.mean()), 1),
                               "parts": {p: relation(d, success) for p, d in distances.items()}})
        by_task.setdefault(ev["task"], []).append((distances, success))
    report["pooled"] = {}
    for task, entries in by_task.items():
        parts = set.intersection(*(set(d) for d, _ in entries))
        success = np.concatenate([s for _, s in entries])
        report["pooled"][task] = {"runs": len(entries), "episodes": int(success.size),
                                  "parts": {p: relation(np.concatenate([d[p] for d, _ in entries]), success)
                                            for p in sorted(parts)}}
    return report


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders with Meta-World evaluations")
    parser.add_argument("--dataset", type=Path, help="the runs' demos, when their folders have moved")
    args = parser.parse_args(argv)
    try:
        report = coverage(args.runs, args.dataset)
    except ArpctlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
