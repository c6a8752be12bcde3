"""Latency of one re-planning step (batch 1, CPU) for each refinement head, as JSON.

One step = encode the observation (vision + proprio + task), sample the skill tokens with the KV
cache, decode the chunk, refine it. Weights are random: latency does not depend on training.
Also reports the IRH overhead over the prior alone and the KV cache's gain.

  python benchmarks/inference.py [--quick] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from arpctl.config import RunConfig
from arpctl.data.meta import DatasetMeta
from arpctl.models.policy import ARPPolicy, SkillModel

HEADS = [("none", {}), ("mlp", {}), ("irh", {"irh_steps": 2}), ("ddpm", {"ddpm_infer_steps": 100}),
         ("flow", {"flow_steps": 10})]


def make_policy(head: str, overrides: dict, image_size: int, prior: dict | None = None) -> ARPPolicy:
    cfg = RunConfig()
    cfg.head.name = head
    for key, value in overrides.items():
        setattr(cfg.head, key, value)
    for key, value in (prior or {}).items():
        setattr(cfg.prior, key, value)
    meta = DatasetMeta(action_dim=4, state_dim=8, cameras=["corner2"], image_shape=[image_size, image_size],
                       tasks=["reach-v3"], fps=80.0, action_low=[-1.0] * 4, action_high=[1.0] * 4,
                       state_mean=[0.0] * 8, state_std=[1.0] * 8)
    torch.manual_seed(0)
    return ARPPolicy(cfg, meta, SkillModel(cfg, meta)).eval()


def observation(policy: ARPPolicy) -> dict:
    h, w = policy.meta.image_shape
    return {"images": {"corner2": torch.randint(0, 255, (1, 1, h, w, 3), dtype=torch.uint8)},
            "states": torch.randn(1, 1, 8), "task_index": torch.zeros(1, dtype=torch.long)}


def median_ms(fn, repeats: int, warmup: int = 5) -> dict:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": round(statistics.median(times), 3), "min_ms": round(min(times), 3)}


@torch.inference_mode()
def profile(policy: ARPPolicy, repeats: int) -> dict:
    batch = observation(policy)
    context = policy.context(batch)
    tokens, cond, logits = policy.prior.generate_with_logits(context, temperature=0.0)
    base = policy._decode(tokens, logits, batch)
    return {
        "step": median_ms(lambda: policy.act(batch), repeats),
        "observation": median_ms(lambda: policy.context(batch), repeats),
        "tokens_kv_cache": median_ms(lambda: policy.prior.generate(context, temperature=0.0), repeats),
        "tokens_no_cache": median_ms(lambda: policy.prior.generate(context, temperature=0.0, use_cache=False),
                                     repeats),
        "decode": median_ms(lambda: policy._decode(tokens, logits, batch), repeats),
        "head": median_ms(lambda: policy.head.sample(cond, base), repeats),
        "head_passes": policy.head.passes_per_sample,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (a robot's control loop: 1) [1]")
    parser.add_argument("--image-sizes", type=int, nargs="+", default=[128, 64],
                        help="camera resolutions to time (QueST: 128; arpctl's demo and quality runs: 64)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats = 20 if args.quick else 100
    by_size = {}
    for size in args.image_sizes:
        results = {}
        for head, overrides in HEADS:
            label = {"irh": "irh-2", "ddpm": "ddpm-100", "flow": "flow-10"}.get(head, head)
            results[label] = profile(make_policy(head, overrides, size), repeats)
        # the default decodes each token's expected code (prior.decode); ARP with argmax codes beside it
        results["irh-2-argmax"] = profile(make_policy("irh", {"irh_steps": 2}, size, prior={"decode": "argmax"}),
                                          repeats)
        arp = results["irh-2"]["step"]["median_ms"]
        by_size[str(size)] = {
            "heads": results, "arp_step_ms": arp, "meets_goal": arp < 10.0,
            "expected_codes_overhead_ms": round(arp - results["irh-2-argmax"]["step"]["median_ms"], 3),
            "irh_overhead_ms": round(arp - results["none"]["step"]["median_ms"], 3),
            "kv_cache_speedup": round(results["irh-2"]["tokens_no_cache"]["median_ms"]
                                      / results["irh-2"]["tokens_kv_cache"]["median_ms"], 2),
        }
    out = {"benchmark": "inference", "threads": args.threads, "repeats": repeats, "goal_ms": 10.0,
           "reference_quest_replan_ms": 56.0, "image_sizes": by_size}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
