"""The whole loop on a built-in Meta-World task, at a laptop budget.

Collects scripted demos, runs a small `core` ablation (alignment x IRH, 2 seeds, 2 cells at a
time) with Meta-World evaluations during training, prints the table (n = seeds x episodes, the
best bold only when it beats every other row beyond noise, daggers on the rows tied with it) and
each row's difference to the best with its 95% bootstrap interval, and draws the training curves
and the t-SNE figure of visual embeddings against action latents. `--baseline bc` adds a plain
behaviour-cloning row. Rerunning reuses what is finished, so an interrupted demo continues where
it stopped.
"""

from __future__ import annotations

import argparse

HELP = "collect demos, run a small core ablation and print its table (the README's first command)"

DEFAULT_TASK = "button-press-topdown-v3"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default=DEFAULT_TASK, help=f"Meta-World task [{DEFAULT_TASK}]")
    p.add_argument("--out", default="demo-out", help="where data, runs, table and pictures go [demo-out]")
    p.add_argument("--seeds", type=int, default=2, help="[2]")
    p.add_argument("--jobs", type=int, default=2, help="cells trained at once [2]")
    p.add_argument("--episodes", type=int, default=10, help="scripted demos [10]")
    p.add_argument("--image-size", type=int, default=64, help="camera resolution [64]")
    # measured: 40+40 epochs took 12 min 52 s on 2 cores; 30+30 leaves headroom for a slower laptop
    p.add_argument("--tokenizer-epochs", type=int, default=30, help="[30]")
    p.add_argument("--policy-epochs", type=int, default=30, help="[30]")
    p.add_argument("--eval-every", type=int, default=10, help="policy epochs between evaluations [10]")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation [10]")
    p.add_argument("--baseline", action="append", default=[], metavar="POLICY",
                   help="add a baseline row: bc (plain behaviour cloning on the same demos and seeds)")
    p.add_argument("--format", choices=["markdown", "csv", "json", "latex"], default="markdown",
                   help="the table's format; markdown adds each row's difference to the best [markdown]")
    p.add_argument("--force", action="store_true", help="start again from nothing")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    from arpctl.ablate.driver import ablate_from_args
    from arpctl.commands import ablate as ablate_command

    log = logging.getLogger("arpctl")
    out = Path(args.out)
    log.info("arpctl demo: %d demos of %s, a core ablation (%d seeds, %d+%d epochs) -> %s",
             args.episodes, args.task, args.seeds, args.tokenizer_epochs, args.policy_epochs, out)
    # the demo is one `arpctl ablate core` line: parsed by ablate's own parser, so it gets every default
    argv = ["core", "--task", args.task, "--out", str(out), "--seeds", str(args.seeds), "--budget", "small",
            "--tokenizer-epochs", str(args.tokenizer_epochs), "--policy-epochs", str(args.policy_epochs),
            "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
            "--episodes", str(args.episodes), "--image-size", str(args.image_size), "--jobs", str(args.jobs),
            "--format", args.format, "--plot", *(f"--baseline={name}" for name in args.baseline),
            *(["--force"] if args.force else []), *(["--no-progress"] if args.no_progress else [])]
    parser = argparse.ArgumentParser(prog="arpctl ablate")
    ablate_command.add_arguments(parser)
    code = ablate_from_args(parser.parse_args(argv))
    log.info("pictures: %s, %s; cells: %s", out / "curves.png", out / "tsne.png", out / "cells")
    return code
