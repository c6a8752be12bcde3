"""One training step of each stage at the CPU defaults, as a quality cell runs it, against the code before
the fused optimiser and the tokenizer's contiguous-gradient Mish. Prints JSON.

The step is the real one: `SkillModel.loss` (tokenizer + aligned CNN) and `ARPPolicy.loss` (CNN,
prior, IRH head over a frozen tokenizer), batch 64 of 64 px Meta-World-shaped samples (4 actions,
8 states, one camera), the precision `arpctl train` picks (bf16 autocast on a CPU with native
bfloat16), AdamW and gradient clipping as in arpctl/train/loop.py. The inputs are random: a step's
cost does not depend on what the pixels show. "before" is the same model (same weights) with
torch's stock nn.Mish in the tokenizer and torch's default (foreach) AdamW. The variants are timed
in alternating rounds (median), so a neighbour's load hits both alike. `stage2_head_base` times the
Stage II step with the head's base from greedy generation (the default) against the teacher-forced one.

  python benchmarks/step_speed.py [--quick] [--threads 1]
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arpctl.config import RunConfig  # noqa: E402
from arpctl.data.meta import DatasetMeta  # noqa: E402
from arpctl.models import build_policy  # noqa: E402
from arpctl.models.layers import Mish  # noqa: E402
from arpctl.models.policy import SkillModel  # noqa: E402
from arpctl.train.devices import resolve_precision  # noqa: E402
from arpctl.train.optimizer import adamw  # noqa: E402
from train_speed import alternate  # noqa: E402  (benchmarks/ is this script's own folder)

BATCH, IMAGE, STATE_DIM, ACTION_DIM = 64, 64, 8, 4


def metaworld_meta() -> DatasetMeta:
    return DatasetMeta(action_dim=ACTION_DIM, state_dim=STATE_DIM, cameras=["corner2"], image_shape=[IMAGE, IMAGE],
                       tasks=["task"], fps=80.0, action_low=[-1.0] * ACTION_DIM, action_high=[1.0] * ACTION_DIM,
                       state_mean=[0.0] * STATE_DIM, state_std=[1.0] * STATE_DIM)


def random_batch(cfg: RunConfig, generator: torch.Generator) -> dict:
    h = cfg.tokenizer.horizon
    return {"actions": torch.rand(BATCH, h, ACTION_DIM, generator=generator) * 2 - 1,
            "action_is_pad": torch.zeros(BATCH, h, dtype=torch.bool),
            "states": torch.randn(BATCH, cfg.train.history, STATE_DIM, generator=generator),
            "images": {"corner2": torch.randint(0, 256, (BATCH, cfg.train.history, IMAGE, IMAGE, 3),
                                                generator=generator, dtype=torch.uint8)},
            "task_index": torch.zeros(BATCH, dtype=torch.long)}


def with_stock_mish(model: nn.Module) -> nn.Module:
    for module in list(model.modules()):
        for name, child in module.named_children():
            if isinstance(child, Mish):
                setattr(module, name, nn.Mish())
    return model


class Step:
    """One stage's model and optimiser; `before` builds the old code path around the same weights."""

    def __init__(self, stage: str, before: bool, cfg: RunConfig, meta: DatasetMeta):
        torch.manual_seed(0)
        skill = SkillModel(cfg, meta)
        self.model = skill if stage == "stage1" else build_policy(cfg, meta, skill)
        if before:
            with_stock_mish(self.model)
        self.model.train()
        self.stage = stage
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = (torch.optim.AdamW(self.params, lr=1e-4, weight_decay=1e-4) if before
                    else adamw(self.params, 1e-4, 1e-4, torch.device("cpu")))
        self.precision = resolve_precision("auto", torch.device("cpu"))
        self.batch = random_batch(cfg, torch.Generator().manual_seed(1))
        self.times: list[float] = []
        self.optimizer_times: list[float] = []

    def __call__(self, timed: bool = True) -> None:
        start = time.perf_counter()
        with self.precision.autocast():
            loss, _ = self.model.loss(self.batch) if self.stage == "stage1" else self.model.loss(self.batch, 1.0)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        before_step = time.perf_counter()
        self.opt.step()
        if timed:
            end = time.perf_counter()
            self.times.append(end - start)
            self.optimizer_times.append(end - before_step)


def measure(warmup: int, rounds: int, steps_per_round: int) -> dict:
    cfg, meta = RunConfig(), metaworld_meta()
    out = {}
    for stage in ("stage1", "stage2"):
        runs = {"before": Step(stage, True, cfg, meta), "now": Step(stage, False, cfg, meta)}
        alternate(runs, warmup, rounds, steps_per_round)
        medians = {name: statistics.median(run.times) for name, run in runs.items()}
        # the optimiser's share alone: a few ms, which the whole step's noise here (+-10%) would hide
        optimizer = {name: statistics.median(run.optimizer_times) for name, run in runs.items()}
        out[stage] = {**{f"{name}_median_step_ms": round(1000 * t, 1) for name, t in medians.items()},
                      "speedup": round(medians["before"] / medians["now"], 3),
                      **{f"{name}_median_optimizer_step_ms": round(1000 * t, 2) for name, t in optimizer.items()},
                      "steps_timed": len(runs["now"].times)}
    out["stage2_head_base"] = head_base_cost(cfg, meta, warmup, rounds, steps_per_round)
    return out


def head_base_cost(cfg: RunConfig, meta: DatasetMeta, warmup: int, rounds: int, steps_per_round: int) -> dict:
    """The generation the default head base runs each step (no gradient), against teacher forcing."""
    teacher = copy.deepcopy(cfg)
    teacher.head.base = "teacher"
    generated = copy.deepcopy(cfg)
    generated.head.base = "generated"
    runs = {"teacher": Step("stage2", False, teacher, meta), "generated": Step("stage2", False, generated, meta)}
    alternate(runs, warmup, rounds, steps_per_round)
    medians = {name: statistics.median(run.times) for name, run in runs.items()}
    return {**{f"{name}_median_step_ms": round(1000 * t, 1) for name, t in medians.items()},
            "generated_over_teacher": round(medians["generated"] / medians["teacher"], 3),
            "steps_timed": len(runs["generated"].times)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="few steps (a smoke run)")
    parser.add_argument("--rounds", type=int, default=10, help="alternating rounds of 3 steps per variant")
    parser.add_argument("--threads", type=int, default=1, help="a quality cell trains on 1 thread beside another")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    warmup, rounds = (1, 2) if args.quick else (3, args.rounds)
    report = {"benchmark": "train_step_per_stage", "batch": BATCH, "image_px": IMAGE, "threads": args.threads,
              "precision": resolve_precision("auto", torch.device("cpu")).name, "torch": torch.__version__,
              "quick": args.quick, "results": measure(warmup, rounds, steps_per_round=3)}
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
