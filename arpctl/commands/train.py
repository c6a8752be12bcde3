"""Train ARP on a dataset: Stage I (the skill tokenizer), Stage II (prior + refinement head), or both.

  arpctl train data/mw-reach --out runs/arp                       # both stages, paper defaults
  arpctl train data/mw-reach --out runs/tok --stage tokenizer --quantizer vq
  arpctl train data/mw-reach --out runs/tok --stage policy --head flow   # Stage II on top of it
  arpctl train data/mw-reach --out runs/arp --resume              # continue an interrupted run
  arpctl train data/mw-reach --out runs/arp --nproc 2 --device cpu   # data-parallel: 2 processes (torchrun)
  torchrun --nproc-per-node 8 -m arpctl train D --out R --preset quest  # the same, launched by torchrun

Every option below is also a config key for `--set section.key=value` (see README, "Model sizes").
"""

from __future__ import annotations

import argparse

from arpctl.train import options

add_arguments = options.add_arguments  # the cli builds `arpctl train` from it; ablate parses cells with it

HELP = "train the skill tokenizer (Stage I) and/or the policy (Stage II)"


def without_nproc(argv: list[str]) -> list[str]:
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--nproc":
            skip = True
        elif not arg.startswith("--nproc="):
            out.append(arg)
    return out


def run(args: argparse.Namespace) -> int:
    import os

    if args.nproc is not None and args.nproc < 1:
        from arpctl.util.errors import UsageError
        raise UsageError(f"--nproc: expected at least 1, got {args.nproc}")
    if args.nproc and args.nproc > 1 and "WORLD_SIZE" not in os.environ:
        from arpctl.train.distributed import launch_torchrun

        return launch_torchrun(without_nproc(args.argv), args.nproc)
    from arpctl.evaluate.rollout import make_evaluator
    from arpctl.train.driver import train_from_args

    return train_from_args(args, make_evaluator)
