"""How much a trained policy's held-out action error depends on its proprio state. Prints JSON.

For each RUN, its executed-action error (and, for ARP, token accuracy) on a held-out dataset three
ways: the states as recorded; the previous frame's hand and gripper replaced by the current ones
(no velocity, Meta-World's 8-d state); every state replaced by the dataset mean (no state at all).
A policy that reads the camera loses little without the state.

  python benchmarks/state_reliance.py RUN HELDOUT_DATASET [RUN HELDOUT_DATASET ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from arpctl.data.reader import ChunkDataset
from arpctl.evaluate.driver import load_finished_policy
from arpctl.train.loop import evaluate_in_batches

KEYS = ("executed_l1", "base_l1", "token_acc")


def with_states(policy, kind: str, mean: torch.Tensor):
    def evaluate(batch: dict) -> dict:
        states = batch["states"].clone()
        if kind == "no_velocity":
            states[..., 4:8] = states[..., 0:4]   # Meta-World: [hand xyz, gripper] now, then one step before
        elif kind == "mean_state":
            states[...] = mean
        return policy.evaluate({**batch, "states": states})
    return evaluate


def reliance(run: Path, data: str) -> dict:
    cfg, meta, policy = load_finished_policy(run)
    policy.eval()
    ds = ChunkDataset(data, horizon=cfg.tokenizer.horizon, history=cfg.train.history)
    mean = torch.tensor(meta.state_mean, dtype=torch.float32)
    out = {"run": str(run), "dataset": data}
    for kind in ("as_recorded", "no_velocity", "mean_state"):
        metrics = evaluate_in_batches(with_states(policy, kind, mean), ds, np.arange(len(ds)), 256)
        out[kind] = {k: round(v, 4) for k, v in metrics.items() if k in KEYS}
    return out


def main(argv: list[str]) -> int:
    if not argv or len(argv) % 2:
        raise SystemExit("usage: state_reliance.py RUN HELDOUT_DATASET [RUN HELDOUT_DATASET ...]")
    torch.set_num_threads(1)
    pairs = list(zip(argv[0::2], argv[1::2]))
    print(json.dumps({"benchmark": "state_reliance", "runs": [reliance(Path(r), d) for r, d in pairs]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
