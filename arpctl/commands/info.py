"""Describe a dataset (meta/info.json) or a run folder (config.json).

  arpctl info data/mw-pick-place
  arpctl info runs/arp --json
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "describe a dataset or a run folder"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="a dataset folder or a run folder")
    p.add_argument("--json", action="store_true", help="print one JSON document")


def describe_dataset(root: Path) -> dict:
    """Episodes, frames, fps, features with shapes, tasks, and a stats summary."""
    from arpctl.data.checks import read_stats
    from arpctl.data.episode import ACTION, STATE
    from arpctl.data.reader import load_info, read_tasks, vector_dim
    from arpctl.util.fsutil import read_json
    from arpctl.util.outpath import DATASET

    info = load_info(root)
    tasks = read_tasks(root)
    where = root / "meta" / "info.json"
    dims = {k: vector_dim(info["features"], k, where) for k in (ACTION, STATE) if k in info["features"]}
    stats = {k: {s: v.tolist() for s, v in values.items()} for k, values in read_stats(root, dims).items()}
    summary = {
        k: {s: stats[k][s] for s in ("mean", "std", "min", "max") if s in stats[k]}
        for k, f in info["features"].items() if k in stats and f["dtype"] not in ("video", "image")
        and k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    provenance_path = root / DATASET.marker  # what collect/convert record about how they made it
    return {
        "dataset": str(root),
        "codebase_version": info["codebase_version"],
        "robot_type": info.get("robot_type"),
        "episodes": info["total_episodes"],
        "frames": info["total_frames"],
        "fps": info["fps"],
        "features": {k: {"dtype": f["dtype"], "shape": f["shape"]} for k, f in info["features"].items()},
        "tasks": tasks,
        "stats": summary,
        "provenance": read_json(provenance_path) if provenance_path.is_file() else None,
    }


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


def run(args: argparse.Namespace) -> int:
    from arpctl.util.errors import ArpctlError
    from arpctl.util.output import format_table, print_json

    path = Path(args.path)
    if (path / "meta" / "info.json").is_file():
        doc = describe_dataset(path)
    elif (path / "config.json").is_file():
        from arpctl.train.run_folder import describe_run

        doc = describe_run(path)
    else:
        raise ArpctlError(f"{path}: neither a dataset (meta/info.json) nor a run folder (config.json)")
    if args.json:
        print_json(doc)
        return 0
    if "features" not in doc:  # a run folder
        from arpctl.train.run_folder import format_run

        print(format_run(doc))
        return 0
    print(f"{doc['dataset']}: LeRobotDataset {doc['codebase_version']}, robot {doc['robot_type']}")
    print(f"{doc['episodes']} episodes, {doc['frames']} frames at {doc['fps']} fps, "
          f"{len(doc['tasks'])} task(s): {', '.join(doc['tasks'])}\n")
    rows = [(k, f["dtype"], "x".join(map(str, f["shape"]))) for k, f in doc["features"].items()]
    print(format_table(["feature", "dtype", "shape"], rows))
    if doc["stats"]:
        print()
        rows = [(k, _fmt(s["mean"]), _fmt(s["std"]), _fmt(s["min"]), _fmt(s["max"]))
                for k, s in doc["stats"].items()]
        print(format_table(["stats", "mean", "std", "min", "max"], rows))
    return 0
