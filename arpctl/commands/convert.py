"""Convert recordings into a LeRobotDataset v3.0 folder.

  arpctl convert libero FILE.hdf5... --out D        LIBERO demos (one file per task, multi-task)
  arpctl convert mcap BAG... --recipe R.toml --out D ROS 2 bags resampled to the recipe's fps

A BAG is a rosbag2 folder (MCAP or SQLite3, split or not, zstd or not), a bare .mcap or .db3
file, or a folder of such bags (one episode each).
The dataset appears at --out only once complete; an existing one is replaced only with --force.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Iterable, Iterator

from arpctl import __version__

HELP = "convert LIBERO HDF5 or ROS 2 bags (MCAP) into a LeRobot v3.0 dataset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="source", metavar="SOURCE")
    sub.required = True
    libero = sub.add_parser("libero", help="LIBERO demonstrations (robomimic-layout HDF5)",
                            description="One episode per demo; the task is the file's language "
                                        "instruction; 20 fps; cameras image and wrist_image.")
    libero.add_argument("files", nargs="+", type=Path, metavar="FILE.hdf5",
                        help="LIBERO files (<SCENE>_<instruction>_demo.hdf5)")
    mcap = sub.add_parser("mcap", help="ROS 2 bags (rosbag2 folder, .mcap or .db3) with a TOML recipe",
                          description="Topics are resampled to the recipe's fps: each frame takes the "
                                      "latest message at or before its tick (see datasets/*.toml).")
    mcap.add_argument("bags", nargs="+", type=Path, metavar="BAG",
                      help="rosbag2 folder, .mcap file, or a folder of them")
    mcap.add_argument("--recipe", type=Path, required=True, help="TOML recipe (see datasets/)")
    mcap.add_argument("--salvage", action="store_true",
                      help="convert what precedes the damage in a cut-off bag (MCAP or SQLite3), "
                           "or in a split bag missing a file")
    for p in (libero, mcap):
        p.add_argument("--out", type=Path, required=True, help="dataset folder to write")
        p.add_argument("--force", action="store_true", help="replace an existing --out")
        p.add_argument("--json", action="store_true", help="summary as JSON on stdout")
        p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                       help="debug logs and full tracebacks")


def run(args: argparse.Namespace) -> int:
    from arpctl.data.lerobot import write_dataset
    from arpctl.util.outpath import DATASET, guard_output
    from arpctl.util.output import print_json

    inputs = args.files if args.source == "libero" else [*args.bags, args.recipe]
    guard_output(args.out, DATASET, args.force, inputs)  # before minutes of reading, not after
    if args.source == "libero":
        summary = _libero(args, write_dataset)
    else:
        summary = _mcap(args, write_dataset)
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {summary['episodes']} episodes, {summary['frames']} frames "
              f"({summary['fps']:g} fps) to {summary['out']}")
        for line in _losses(summary.get("bags", [])):
            print(line)
    return 0


def _losses(bags: list[dict]) -> list[str]:
    """One line per kind of loss in the bags' stats (the details are in --json)."""
    lines = []
    stale = sum(b["stale_ticks_dropped"] + b["ticks_discarded"] for b in bags)
    if stale:
        lines.append(f"{stale} ticks had no fresh message on some topic and were left out (see --json)")
    for b in bags:
        for kind, verb in (("started_late", "started"), ("ended_early", "ended")):
            for stream, loss in b[kind].items():
                when = "after" if kind == "started_late" else "before"
                lines.append(f"{b['bag']}: {loss['topic']} ({stream}) {verb} {loss['seconds']:.2f} s {when} "
                             f"the other topics: {loss['frames_lost']} frames lost")
        for key, line in (
                ("damage", "{n} damaged span(s) skipped ({first}): {b[ticks_dropped_damage]} frames dropped"),
                ("corrupt_images", "{n} corrupt image(s) skipped: {b[frames_dropped_corrupt]} frames dropped"),
                ("corrupt_messages", "{n} state/action message(s) that do not deserialize were skipped"),
                ("service_event_topics_skipped", "skipped {n} service-event topic(s): {names}")):
            value = b[key]
            if value:
                n = value if isinstance(value, int) else len(value)
                first = value[0]["error"] if key == "damage" else ""
                names = ", ".join(value) if key == "service_event_topics_skipped" else ""
                lines.append(f"{b['bag']}: " + line.format(n=n, b=b, first=first, names=names))
    return lines


def _with_progress(episodes: Iterable, total: int | None, unit: str) -> Iterator:
    from arpctl.util.progress import Progress

    frames = 0
    with Progress(total, "convert", unit=unit) as bar:
        for episode in episodes:
            yield episode
            frames += episode.length
            # a long episode comes in parts: count it once, at its last part
            bar.update(0 if episode.continued else 1, frames=frames)


def _provenance(source: str, files: list[Path], **extra) -> dict:
    return {"tool": "arpctl", "arpctl_version": __version__, "source": source,
            "files": [str(f) for f in files], **extra}


def _libero(args, write_dataset) -> dict:
    from arpctl.sources import libero

    total = libero.count_demos(args.files)
    summary = write_dataset(_with_progress(libero.read_libero(args.files), total, "episode"),
                            args.out, fps=libero.FPS, robot_type=libero.ROBOT_TYPE,
                            provenance=_provenance("libero", args.files), force=args.force)
    return {"source": "libero", **summary}


def _print_salvage(report) -> None:
    text = report.line() if report.damaged else f"{report.bag}: no damage found"
    print(f"arpctl: salvage: {text}", file=sys.stderr)


def _mcap(args, write_dataset) -> dict:
    from arpctl.sources.mcap import McapSource, find_bags
    from arpctl.sources.recipe import load_recipe

    recipe = load_recipe(args.recipe)
    bags = find_bags(args.bags)
    source = McapSource(bags, recipe, salvage=args.salvage)
    source.on_salvage = _print_salvage
    provenance = _provenance("mcap", bags, recipe_file=str(args.recipe), recipe=recipe.text)
    from arpctl.util.prefetch import prefetched

    # the bag is read and its frames decoded while the writer encodes the previous part
    summary = write_dataset(_with_progress(prefetched(source), None, "episode"), args.out, fps=recipe.fps,
                            robot_type=recipe.robot_type, provenance=provenance, force=args.force)
    return {"source": "mcap", **summary, "bags": source.stats,
            "salvaged": [asdict(r) for r in source.salvage_reports]}
