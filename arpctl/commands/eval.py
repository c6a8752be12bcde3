"""Evaluate a trained run: roll it out in Meta-World, or score it offline on a dataset.

  arpctl eval runs/arp --env metaworld --task reach-v3 --episodes 20 --seed 0 --video
  arpctl eval runs/arp --dataset data/libero-object          # held-out episodes, offline metrics
  arpctl eval runs/arp --task reach-v3 --episodes 50 --eval-workers 8 --device cuda   # a GPU box

Meta-World: one JSON line per episode on stdout, then a summary line ({"summary": true, ...}).
Offline: one JSON document with token accuracy and action error before/after refinement.
"""

from __future__ import annotations

import argparse

HELP = "evaluate a run in Meta-World (success rate) or offline on a dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a run folder from `arpctl train` (with a finished policy stage)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--env", choices=["metaworld"], help="roll out in a simulator [metaworld]")
    where.add_argument("--dataset", help="score offline on this dataset's held-out episodes instead")
    p.add_argument("--task", help="Meta-World task [the run's task when it has one]")
    p.add_argument("--episodes", type=int, default=20, help="[20]")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (episodes use fresh object positions) [0]")
    p.add_argument("--execute-steps", type=int, help="actions executed per chunk before re-planning [the run's, 4]")
    p.add_argument("--video", nargs="?", const="", metavar="DIR",
                   help="save rollouts as mp4 (in DIR, default RUN/videos)")
    p.add_argument("--all-episodes", action="store_true",
                   help="offline: score every episode of --dataset, not only the held-out ones")
    p.add_argument("--device", default="auto", help="auto (CUDA when there is one), cpu, cuda or cuda:N [auto]")
    p.add_argument("--eval-workers", type=int, default=0, metavar="N",
                   help="run episodes in N simulator processes (one renderer each) and plan for all of "
                        "them in one policy batch; the same episodes as a serial run (batched plans round their "
                        "floats differently) [0: in this process]")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from arpctl.evaluate.driver import evaluate_run

    return evaluate_run(args)
