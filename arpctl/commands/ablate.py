"""Run one of the paper's ablation grids over seeds and print its table.

  arpctl ablate core --task button-press-topdown-v3 --seeds 3 --out ablations/core
  arpctl ablate head --dataset data/mw-reach --seeds 3 --jobs 2 --out ablations/head
  arpctl ablate quantizer --dataset data/libero-object --out abl/q      # offline metrics (no simulator)
  arpctl ablate core --task reach-v3 --out abl/core --plan | jq -r .command   # for a scheduler
  arpctl ablate core --task reach-v3 --seeds 3 --baseline bc --out abl/core   # + a BC baseline row
  arpctl ablate table abl/core --format latex                         # reprint from finished cells
  arpctl ablate core --task reach-v3 --out abl/core --device cuda --emit slurm abl/slurm  # then abl/slurm/submit.sh

Tables: core (alignment x IRH), quantizer (VQ, LFQ, Obs-Cond., FSQ), head (MLP, DDPM, flow, IRH),
irh-steps (1, 2, 3, 5). Cells are normal run folders under --out/cells; finished cells are reused,
so an interrupted ablation resumes where it stopped. Missing cells print as missing, never as zero.
The table shows n (seeds x episodes) and bolds the best only when every other row is below it
beyond noise (a 95% paired bootstrap over seeds and episodes); rows tied with it carry a dagger.
In markdown, each row's difference to the best follows the table, with its 95% interval.
`--baseline bc` adds a BC baseline row (rerun with it on a finished ablation: only its cells train).
"""

from __future__ import annotations

import argparse

HELP = "run a paper ablation grid (core, quantizer, head, irh-steps) and print its table"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("table", help="core | quantizer | head | irh-steps, or `table` to reprint a finished ablation")
    p.add_argument("folder", nargs="?", help="with `table`: the ablation folder to reprint")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--dataset", nargs="+", help="dataset folder(s): one table column each")
    src.add_argument("--task", nargs="+", help="Meta-World task(s): collect scripted demos, one column each")
    p.add_argument("--out", help="the ablation folder (cells, data, table)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell [3]")
    p.add_argument("--budget", choices=["small", "paper"], default="paper",
                   help="training epochs and evaluation protocol: paper (100+300 epochs, 20 episodes every "
                        "30 epochs, top-5 score) or small (40+40 epochs, 10 episodes) [paper]")
    p.add_argument("--tokenizer-epochs", type=int, help="override the budget's Stage I epochs")
    p.add_argument("--policy-epochs", type=int, help="override the budget's Stage II epochs")
    p.add_argument("--eval-every", type=int, help="override the budget's evaluation interval (policy epochs)")
    p.add_argument("--eval-episodes", type=int, help="override the budget's episodes per evaluation")
    p.add_argument("--preset", choices=["cpu", "quest", "paper"], help="every cell's named sizes (see train) [cpu]")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override for every cell")
    p.add_argument("--episodes", type=int, default=10, help="with --task: scripted demos per task [10]")
    p.add_argument("--image-size", type=int, default=128, help="with --task: camera resolution [128]")
    p.add_argument("--offline", action="store_true",
                   help="score offline (held-out action error) even where a simulator exists")
    p.add_argument("--baseline", action="append", default=[], metavar="POLICY",
                   help="add a baseline row trained on the same data, seeds and evaluation: bc (plain behaviour "
                        "cloning, `arpctl train --policy bc`); never the best, still tested against it")
    p.add_argument("--jobs", type=int, default=1, help="cells trained in parallel processes [1]")
    p.add_argument("--plan", action="store_true",
                   help="print one JSON line per step (its exact command, its wave) and run or write nothing")
    p.add_argument("--prepare", action="store_true",
                   help="write the ablation folder and collect its demos, train nothing (the plan's first step)")
    p.add_argument("--emit", nargs=2, metavar=("slurm", "DIR"),
                   help="write DIR/wave-<w>.sbatch (one array job per wave) and DIR/submit.sh, which queues "
                        "them in order (the shared tokenizers first), and run nothing")
    p.add_argument("--device", help="every cell's training and scoring: auto, cpu, cuda or cuda:N [auto]")
    p.add_argument("--eval-workers", type=int, metavar="N",
                   help="every cell's Meta-World evaluations run in N simulator processes [0]")
    p.add_argument("--format", choices=["markdown", "csv", "json", "latex"], default="markdown", help="[markdown]")
    p.add_argument("--plot", action="store_true", help="training curves of every cell; for core also a t-SNE figure")
    p.add_argument("--force", action="store_true", help="delete an existing --out and start again")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from arpctl.ablate.driver import ablate_from_args

    return ablate_from_args(args)
