"""Collect scripted-expert demonstrations into a LeRobotDataset v3.0 folder.

  arpctl collect metaworld --task pick-place-v3 --episodes 10 --out data/mw-pick-place
  arpctl collect metaworld --task reach-v3 --task drawer-open-v3 --episodes 10 --out data/mw-two
  arpctl collect metaworld --task reach-v3 --camera corner2 --camera corner3 --out data/mw-two-views

Episodes run on seeds seed, seed+1, ...; a demo whose expert fails is dropped and the next seed
is tried. A demo stops 10 steps after the first success. Several --task values make one
multi-task dataset (the task string is the task name).
"""

from __future__ import annotations

import argparse

HELP = "record scripted-expert demos (Meta-World) as a dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", choices=["metaworld"], help="where the demos come from")
    p.add_argument("--task", action="append", required=True, metavar="TASK",
                   help="a Meta-World v3 task, e.g. pick-place-v3 (repeat, or comma-separate, for several)")
    p.add_argument("--episodes", type=int, default=10, help="successful demos per task [10]")
    p.add_argument("--out", required=True, help="the dataset folder to create")
    p.add_argument("--seed", type=int, default=0, help="first reset seed [0]")
    p.add_argument("--camera", action="append", default=None, metavar="CAMERA",
                   help="a Meta-World camera to record (repeat, or comma-separate, for several views; "
                        "policies read every one) [corner2]")
    p.add_argument("--image-size", type=int, default=128, help="square image size in pixels [128]")
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="std of Gaussian noise on the executed action; the clean action is recorded [0]")
    p.add_argument("--max-steps", type=int, default=500, help="steps before a demo counts as failed [500]")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON document")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from arpctl.util.options import check_at_least, check_image_size
    from arpctl.util.output import format_table, print_json
    from arpctl.sources.metaworld import collect_metaworld

    tasks = [t.strip() for value in args.task for t in value.split(",") if t.strip()]
    cameras = list(dict.fromkeys(c.strip() for value in args.camera or ["corner2"]
                                 for c in value.split(",") if c.strip()))
    check_at_least("--episodes", args.episodes, 1)
    check_at_least("--seed", args.seed, 0)
    check_image_size("--image-size", args.image_size)
    check_at_least("--action-noise", args.action_noise, 0.0)
    check_at_least("--max-steps", args.max_steps, 1)
    summary = collect_metaworld(tasks, args.episodes, args.out, seed=args.seed,
                                image_size=args.image_size, camera=cameras,
                                action_noise=args.action_noise, force=args.force,
                                progress=not args.no_progress, max_steps=args.max_steps)
    if args.json:
        print_json(summary)
        return 0
    rows = [(task, args.episodes, summary["failed"].get(task, 0)) for task in tasks]
    print(format_table(["task", "demos", "failed (dropped)"], rows))
    print(f"\n{summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps "
          f"-> {summary['out']} ({summary['bytes'] / 1e6:.1f} MB) in {summary['seconds']:.1f} s "
          f"({summary['demos_per_s']} demos/s)")
    return 0
