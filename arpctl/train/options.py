"""`arpctl train`'s options and the config they build, here below the commands (and free of torch) so
that `ablate` can check each cell's line with them before anything runs."""

from __future__ import annotations

import argparse

from arpctl.config import FLAGS, RunConfig, VisionConfig, apply_override, apply_preset
from arpctl.util.errors import UsageError


def _levels(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 8,5,5,5, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="a dataset folder (LeRobotDataset v3.0 layout, from collect/convert)")
    p.add_argument("--out", required=True, help="the run folder to create (or resume)")
    p.add_argument("--stage", choices=["all", "tokenizer", "policy"], default="all",
                   help="what to train (policy: on top of the finished tokenizer in --out) [all]")
    p.add_argument("--policy", choices=["arp", "bc"],
                   help="arp, or bc: the plain behaviour-cloning baseline (the same observation encoder and "
                        "data, a chunk of actions regressed directly, no tokenizer) [arp]")
    p.add_argument("--tokenizer-from", metavar="RUN",
                   help="reuse the finished Stage I of another run (same Stage I options) instead of training one")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--force", action="store_true", help="delete an existing --out and start again")
    p.add_argument("--preset", choices=["cpu", "quest", "paper"],
                   help="named sizes: cpu (minutes on a laptop), quest (QueST's), paper (the ARP paper's, "
                        "which are QueST's); flags and --set override it [cpu]")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any config key, e.g. --set tokenizer.width=256 --set prior.layers=6")
    p.add_argument("--json", action="store_true", help="print the result as one JSON document")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--precision", choices=["auto", "bf16", "fp16", "fp32"],
                   help="autocast dtype; auto: bf16 where the CPU/GPU computes it natively, else fp32 on "
                        "the CPU and fp16 with a grad scaler on CUDA [auto]")
    p.add_argument("--no-bf16", action="store_true", help="train in float32 (the same as --precision fp32)")
    p.add_argument("--device", help="auto (CUDA when there is one), cpu, cuda or cuda:N [auto]")
    p.add_argument("--nproc", type=int, metavar="N",
                   help="data-parallel over N processes on this machine: launches torchrun itself "
                        "(gloo on the CPU, NCCL on CUDA; the global --batch-size is split over them)")
    p.add_argument("--freeze-vision", action="store_true", help="Stage II: freeze the Stage I vision encoder")
    p.add_argument("--no-plot", action="store_true", help="do not draw RUN/curves.png")

    s1 = p.add_argument_group("Stage I (skill tokenizer)")
    s1.add_argument("--quantizer", choices=["fsq", "vq", "lfq"], help="[fsq]")
    s1.add_argument("--fsq-levels", type=_levels, metavar="L,L,..", help="FSQ levels [8,5,5,5]")
    s1.add_argument("--vq-codebook-size", type=int, help="[1024]")
    s1.add_argument("--vq-commitment", type=float, help="VQ commitment weight [1.0]")
    s1.add_argument("--lfq-bits", type=int, help="LFQ code bits [10]")
    s1.add_argument("--lfq-entropy-weight", type=float, help="LFQ entropy penalty [0.1]")
    s1.add_argument("--decoder", choices=["state-independent", "obs-cond"], help="[state-independent]")
    s1.add_argument("--align-weight", type=float, help="lambda of the visual-action InfoNCE; 0 = off [1.0]")
    s1.add_argument("--align-temperature", type=float, help="tau [0.1]")
    s1.add_argument("--horizon", type=int, help="actions per chunk H [32]")
    s1.add_argument("--downsample", type=int, help="actions per token [4]")
    s1.add_argument("--tokenizer-epochs", type=int, help="[300]")
    s1.add_argument("--lr", type=float, help="Stage I learning rate [1e-4]")

    s2 = p.add_argument_group("Stage II (prior and refinement head)")
    s2.add_argument("--head", choices=["none", "mlp", "irh", "ddpm", "flow"], help="[irh]")
    s2.add_argument("--irh-steps", type=int, help="IRH refinement steps k [2]")
    s2.add_argument("--rho-fix", type=float, help="IRH fixed refinement step [0.9]")
    s2.add_argument("--head-base", choices=["teacher", "generated", "mixed"],
                    help="the base chunk the head trains on: from teacher-forced predictions, from greedily "
                         "generated tokens (as at inference), or half of each [generated]")
    s2.add_argument("--token-noise", type=float,
                    help="fraction of the head's base tokens replaced by a neighbouring code in training, so it "
                         "learns to correct the prior's near misses [0]")
    s2.add_argument("--refine-reduction", choices=["chunk", "mean"],
                    help="the head's loss against the prior's: chunk, the paper's per-chunk sums (squared "
                         "error over H x d actions, cross-entropy over N tokens), or per-element means [chunk]")
    s2.add_argument("--refine-loss", choices=["mse", "l1"],
                    help="the irh and mlp heads' error on the residual: squared (the paper's) or absolute "
                         "(the BC baseline's); ddpm and flow keep the squared error [mse]")
    s2.add_argument("--ddpm-steps", type=int, help="DDPM inference steps [100]")
    s2.add_argument("--flow-steps", type=int, help="flow-matching Euler steps [10]")
    s2.add_argument("--lambda-k", type=float, help="slope k of lambda(n) = 1/(1+exp(-k(n-t0))) [1.0]")
    s2.add_argument("--lambda-t0", type=float, help="midpoint t0 (epochs) of lambda(n) [5]")
    s2.add_argument("--code-smoothing", type=float,
                    help="the prior's target: a Gaussian this wide (in neighbouring-code steps) around the demo's "
                         "code, so a code one level off counts as nearly right; 0 = one-hot [0.5]")
    s2.add_argument("--decode", choices=["argmax", "expected"],
                    help="decode the chunk from the generated codes, or from each token's expected code under "
                         "the prior [expected]")
    s2.add_argument("--top-k", type=int, help="sample tokens from the top k; 0 = greedy [0]")
    s2.add_argument("--temperature", type=float, help="sampling temperature [1.0]")
    s2.add_argument("--policy-epochs", type=int, help="[300]")
    s2.add_argument("--policy-lr", type=float, help="Stage II learning rate [1e-3]")
    s2.add_argument("--policy-weight-decay", type=float, metavar="WD",
                    help="Stage II AdamW weight decay (ARP's prior and head, or BC) [1e-4]")
    s2.add_argument("--policy-ema", type=float, metavar="DECAY",
                    help="validate, evaluate and keep an exponential moving average of the Stage II weights, "
                         "at this per-step decay; 0 = the last step's weights [0]")

    c = p.add_argument_group("data, schedule and evaluation")
    c.add_argument("--history", type=int, help="observation frames h [1]")
    c.add_argument("--state-dropout", type=float, metavar="P",
                   help="share of training samples whose proprio state is zeroed, so the policy reads the "
                        f"camera instead of copying the state's velocity (Stage II and BC) [{VisionConfig.state_dropout}]")
    c.add_argument("--batch-size", type=int, help="[64]")
    c.add_argument("--seed", type=int, help="[0]")
    c.add_argument("--val-episodes", type=int, help="held-out episodes per task [1]")
    c.add_argument("--steps-per-epoch", type=int, help="0 = one pass over the training samples [0]")
    c.add_argument("--threads", type=int, help="torch threads; 0 = torch's default [0]")
    c.add_argument("--eval-every", type=int, help="Meta-World evaluation every N policy epochs; 0 = off [0]")
    c.add_argument("--eval-episodes", type=int, help="[20]")
    c.add_argument("--eval-task", help="Meta-World task to evaluate on [the dataset's task]")
    c.add_argument("--eval-workers", type=int, metavar="N",
                   help="evaluate in N simulator processes, planning for all of them in one batch [0]")
    c.add_argument("--eval-async", choices=["auto", "on", "off"],
                   help="run those evaluations in a process of their own while training goes on (same results; "
                        "only the last is waited for); auto = on a CPU with cores to spare, at least twice "
                        "--threads [auto]")
    c.add_argument("--execute-steps", type=int, help="actions executed per chunk before re-planning [4]")


def build_config(args: argparse.Namespace, base: RunConfig | None = None) -> RunConfig:
    """The preset (or the resumed run's config), then the flags, then --set."""
    preset = getattr(args, "preset", None)
    if base is not None and preset not in (None, base.preset):
        raise UsageError(f"--preset {preset}: the run was made with --preset {base.preset}")
    cfg = base or RunConfig()
    if base is None and preset:
        apply_preset(cfg, preset)
    for flag, (section, key) in FLAGS.items():
        value = getattr(args, flag, None)
        if value is not None:
            setattr(getattr(cfg, section), key, value)
    if getattr(args, "no_bf16", False):
        if getattr(args, "precision", None) not in (None, "fp32"):
            raise UsageError(f"--no-bf16 contradicts --precision {args.precision}")
        cfg.train.precision = "fp32"
    if getattr(args, "freeze_vision", False):
        cfg.train.freeze_vision = True
    for assignment in getattr(args, "set", []) or []:
        apply_override(cfg, assignment)
    cfg.dataset = str(args.dataset)
    cfg.stage = args.stage
    if getattr(args, "policy", None):
        cfg.policy = args.policy
    cfg.validate()
    if cfg.policy == "bc" and getattr(args, "tokenizer_from", None):
        raise UsageError("--tokenizer-from: --policy bc has no tokenizer")
    return cfg
