"""The camera CNN's cost per activation: one training step (forward + backward, batch 64) and one
single-image forward, as JSON.

The CNN runs in every Stage I step (alignment), every Stage II step and every re-plan, so its
activation is a large share of a quality cell's time. Training steps run in the precision
`arpctl train --precision` gives them (auto: bf16 autocast on a CPU with native bfloat16).
Besides arpctl's activations, `mish-torch` is the same CNN built from torch's stock nn.Mish and
nn.GroupNorm (what arpctl used before its float32 Mish and GroupNorm), the baseline they beat.
Variants are timed in alternating rounds (median), so the ratios hold on a busy machine.

  python benchmarks/vision_speed.py [--quick] [--threads 1] [--image-size 64] [--precision auto]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import torch
import torch.nn as nn

from arpctl.config import PRECISIONS, VisionConfig
from arpctl.models.vision import ACTIVATIONS, Float32GroupNorm, Mish, VisionEncoder
from arpctl.train.devices import Precision, resolve_precision


def with_torch_layers(encoder: VisionEncoder) -> VisionEncoder:
    """The same CNN (same weights) with torch's stock nn.Mish and nn.GroupNorm in place of arpctl's."""
    for module in list(encoder.modules()):
        for name, child in module.named_children():
            if isinstance(child, Mish):
                setattr(module, name, nn.Mish())
            elif isinstance(child, Float32GroupNorm):
                stock = nn.GroupNorm(child.num_groups, child.num_channels)
                stock.load_state_dict(child.state_dict())
                setattr(module, name, stock)
    return encoder


def train_step_s(encoder: VisionEncoder, images: torch.Tensor, precision: Precision) -> float:
    start = time.perf_counter()
    with precision.autocast():
        out = encoder(images)
    out.float().sum().backward()
    return time.perf_counter() - start


@torch.inference_mode()
def inference_s(encoder: VisionEncoder, image: torch.Tensor, repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        encoder(image)
    return (time.perf_counter() - start) / repeats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="3 rounds instead of 7")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--precision", choices=[x for x in PRECISIONS if x != "fp16"], default="auto",
                   help="of the training steps, as train's --precision (default auto)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    precision = resolve_precision(args.precision, torch.device("cpu"))
    size = (args.image_size, args.image_size)
    base = VisionConfig()
    encoders = {}
    for name in ACTIVATIONS:
        torch.manual_seed(0)
        encoders[name] = VisionEncoder(dataclasses.replace(base, activation=name), size)
    torch.manual_seed(0)
    encoders["mish-torch"] = with_torch_layers(VisionEncoder(dataclasses.replace(base, activation="mish"), size))
    batch = torch.randint(0, 256, (args.batch_size, *size, 3), dtype=torch.uint8)
    single = batch[:1]
    train: dict[str, list[float]] = {name: [] for name in encoders}
    infer: dict[str, list[float]] = {name: [] for name in encoders}
    for name, enc in encoders.items():   # warm-up
        enc.train()
        train_step_s(enc, batch, precision)
    for _ in range(3 if args.quick else 7):
        for name, enc in encoders.items():
            enc.train()
            train[name].append(train_step_s(enc, batch, precision))
            enc.eval()
            infer[name].append(inference_s(enc, single, 10))
    ms = {name: {"train_step_ms": round(1000 * statistics.median(train[name]), 1),
                 "inference_ms": round(1000 * statistics.median(infer[name]), 2)} for name in encoders}
    default = VisionConfig().activation
    print(json.dumps({
        "benchmark": "vision_speed", "threads": args.threads, "image_size": args.image_size,
        "precision": precision.name,
        "batch_size": args.batch_size, "channels": list(base.channels), "default": default,
        "activations": ms,
        "train_step_ratio_vs_default": {n: round(v["train_step_ms"] / ms[default]["train_step_ms"], 2)
                                        for n, v in ms.items()},
    }, indent=2))


if __name__ == "__main__":
    main()
