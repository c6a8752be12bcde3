"""Stage I training speed: samples/s of one tokenizer train step at QueST's default size.

QueST's defaults: action_dim 4, H=32, downsample 4, width 256, 2 encoder / 4 decoder layers,
FSQ [8,5,5,5], batch 256, AdamW, gradient clipping. Timed in float32 and with bfloat16 autocast,
on 2 threads, as the median over alternating rounds after a warm-up. Prints one JSON document (or writes --out).

    .venv/bin/python benchmarks/train_speed.py --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arpctl.config import TokenizerConfig  # noqa: E402
from arpctl.util.fsutil import atomic_write_json  # noqa: E402
from arpctl.models.tokenizer import SkillTokenizer  # noqa: E402

# pairlab/QueST's SkillVAE train step, measured on this kind of machine (shared/REFERENCE.md)
QUEST_SAMPLES_PER_S = 120.0


def quest_config() -> TokenizerConfig:
    return TokenizerConfig(action_dim=4, horizon=32, downsample=4, width=256, encoder_layers=2,
                           decoder_layers=4, heads=4, quantizer="fsq", fsq_levels=(8, 5, 5, 5))


def smooth_actions(batch: int, cfg: TokenizerConfig, generator: torch.Generator) -> torch.Tensor:
    t = torch.linspace(0, 1, cfg.horizon)[None, :, None]
    amp = torch.rand(batch, 1, cfg.action_dim, generator=generator)
    freq = torch.rand(batch, 1, cfg.action_dim, generator=generator) * 2
    phase = torch.rand(batch, 1, cfg.action_dim, generator=generator) * 2 * math.pi
    return amp * torch.sin(2 * math.pi * freq * t + phase)


class TrainStep:
    """One model + optimiser per precision, so the two can be timed in alternating rounds."""

    def __init__(self, bf16: bool, batch: int):
        torch.manual_seed(0)
        self.bf16 = bf16
        self.model = SkillTokenizer(quest_config()).train()
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=1e-4, weight_decay=1e-4)
        self.actions = smooth_actions(batch, self.model.cfg, torch.Generator().manual_seed(0))
        self.times: list[float] = []
        self.loss = float("nan")

    def __call__(self, timed: bool = True) -> None:
        start = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            out = self.model(self.actions)
            loss = (out.recon.float() - self.actions).abs().mean() + out.quant.aux_loss
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
        self.opt.step()
        self.loss = loss.item()
        if timed:
            self.times.append(time.perf_counter() - start)

    def summary(self) -> dict:
        step_s = statistics.median(self.times)
        return {"median_step_s": round(step_s, 4), "min_step_s": round(min(self.times), 4),
                "samples_per_s": round(len(self.actions) / step_s, 1),
                "best_samples_per_s": round(len(self.actions) / min(self.times), 1),
                "steps_timed": len(self.times), "final_loss": round(self.loss, 4)}


def alternate(runs: dict, warmup: int, rounds: int, steps_per_round: int) -> None:
    """Warm each variant up, then time them in alternating rounds (each call `run(timed=...)`): a
    neighbour's load on a shared machine hits every variant alike."""
    for run in runs.values():
        for _ in range(warmup):
            run(timed=False)
    for _ in range(rounds):
        for run in runs.values():
            for _ in range(steps_per_round):
                run()


def measure(batch: int, warmup: int, rounds: int, steps_per_round: int) -> dict[str, dict]:
    runs = {"fp32": TrainStep(False, batch), "bf16": TrainStep(True, batch)}
    alternate(runs, warmup, rounds, steps_per_round)
    return {name: run.summary() for name, run in runs.items()}


def op_breakdown(batch: int, steps: int = 2, top: int = 12) -> list[dict]:
    """Self CPU time per aten op and train step, fp32 against bf16: where autocast wins or loses."""
    from torch.profiler import ProfilerActivity, profile

    per_op: dict[str, dict[str, float]] = {}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        run = TrainStep(bf16, batch)
        run(timed=False)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                run(timed=False)
        for event in prof.key_averages():
            if event.key.startswith("aten::"):
                per_op.setdefault(event.key, {})[name] = round(event.self_cpu_time_total / steps / 1000, 1)
    rows = [{"op": op, "fp32_ms": t.get("fp32", 0.0), "bf16_ms": t.get("bf16", 0.0)} for op, t in per_op.items()]
    return sorted(rows, key=lambda r: -max(r["fp32_ms"], r["bf16_ms"]))[:top]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="few steps (a smoke run, about a minute)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds of 2 steps per precision")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--profile", action="store_true", help="add a per-op fp32/bf16 time breakdown")
    parser.add_argument("--out", type=Path, help="write the JSON here instead of stdout")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    warmup, rounds = (1, 2) if args.quick else (2, args.rounds)
    results = measure(args.batch, warmup, rounds, steps_per_round=2)
    report = {
        "benchmark": "stage1_train_step",
        "config": {**dataclasses.asdict(quest_config()), "batch": args.batch, "optimizer": "AdamW"},
        "threads": args.threads,
        "torch": torch.__version__,
        "quick": args.quick,
        "results": results,
        "bf16_speedup": round(results["bf16"]["samples_per_s"] / results["fp32"]["samples_per_s"], 2),
        "quest_reference_samples_per_s": QUEST_SAMPLES_PER_S,
        "ratio_vs_quest": {name: round(r["samples_per_s"] / QUEST_SAMPLES_PER_S, 2) for name, r in results.items()},
    }
    if args.profile:
        report["op_breakdown_ms_per_step"] = op_breakdown(args.batch)
    if args.out:
        atomic_write_json(args.out, report)
    else:
        print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
