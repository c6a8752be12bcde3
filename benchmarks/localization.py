"""Can the camera encoder learn where a small object is from a demo set's worth of layouts? As JSON.

Success on reach-v3 and sweep-into-v3 hinges on placing one small thing (reach's 1-2 pixel goal dot,
sweep-into's puck) that the proprio state does not hold, from 10 demos: 10 layouts. This isolates
that from the policy: frames of the scripted expert's episodes on `--train-layouts` layouts, each
labelled with the object's position, train an encoder (arpctl's VisionEncoder at each
`--variant NAME:KEY=VALUE,...` of VisionConfig, with its training augmentation) and a linear read-out to regress
the position; frames of `--test-layouts` other layouts measure it: the mean 3-D error and the share
within `--radius` (reach-v3's success radius, 5 cm). `blind` predicts the training layouts' mean.

  python benchmarks/localization.py [--task reach-v3] [--variant NAME:KEY=VALUE,...]... [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from arpctl.config import VisionConfig  # noqa: E402
from arpctl.envs.metaworld import MetaWorldEnv  # noqa: E402
from arpctl.models.vision import VisionEncoder  # noqa: E402
from arpctl.sources.metaworld import expert_policy  # noqa: E402
from arpctl.train.devices import resolve_precision  # noqa: E402
from arpctl.util.progress import Progress  # noqa: E402

# what each task's policy has to place: raw observation slices of Meta-World's 39-d state
TARGETS = {"goal": slice(36, 39), "object": slice(4, 7)}


def layout_frames(task: str, seeds: range, image_size: int, target: str, every: int,
                  max_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames (every `every`-th step of the expert's episode) and the target's position at reset."""
    frames, labels = [], []
    policy = expert_policy(task)
    with MetaWorldEnv(task, image_size=image_size, max_steps=max_steps) as env:
        for seed in seeds:
            obs = env.reset(seed=seed)
            position = obs["raw"][TARGETS[target]].copy()
            for t in range(max_steps):
                if t % every == 0:
                    frames.append(obs["images"]["corner2"])
                    labels.append(position)
                obs, _, done, _ = env.step(policy.get_action(obs["raw"]))
                if done:
                    break
    return np.stack(frames), np.stack(labels).astype(np.float32)


def train_probe(cfg: VisionConfig, frames: np.ndarray, labels: np.ndarray, steps: int, batch: int,
                seed: int, precision, desc: str) -> torch.nn.Module:
    torch.manual_seed(seed)
    encoder = VisionEncoder(cfg, frames.shape[1:3])
    model = torch.nn.Sequential(encoder, torch.nn.Mish(), torch.nn.Linear(cfg.visual_dim, labels.shape[1]))
    optim = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=1e-4)
    images, targets = torch.from_numpy(frames), torch.from_numpy(labels)
    rng = np.random.default_rng(seed)
    model.train()
    with Progress(steps, desc, unit="step") as bar:
        for _ in range(steps):
            pick = torch.from_numpy(rng.integers(0, len(images), batch))
            with precision.autocast():  # what `arpctl train` picks: bf16 only where the CPU has it
                pred = model(images[pick]).float()
            loss = torch.nn.functional.smooth_l1_loss(pred, targets[pick], beta=0.01)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            bar.update(1, loss=round(loss.item(), 4))
    return model.eval()


def predict(model: torch.nn.Module, frames: np.ndarray, precision) -> np.ndarray:
    with torch.inference_mode(), precision.autocast():
        return torch.cat([model(torch.from_numpy(chunk)).float()
                          for chunk in np.array_split(frames, max(len(frames) // 256, 1))]).numpy()


def scores(pred: np.ndarray, labels: np.ndarray, radius: float) -> dict:
    error = np.linalg.norm(pred - labels, axis=1)
    return {"mean_error_cm": round(float(error.mean()) * 100, 2),
            "within_radius": round(float((error <= radius).mean()), 3)}


def parse_variant(text: str) -> tuple[str, dict]:
    """"NAME:KEY=VALUE,..." -> (NAME, {KEY: VALUE}); a bad key or value is a one-line error."""
    name, _, settings = text.partition(":")
    fields = {f.name for f in dataclasses.fields(VisionConfig)}
    values = {}
    for item in filter(None, settings.split(",")):
        key, _, value = item.partition("=")
        if key not in fields:
            raise SystemExit(f"--variant {text}: {key!r} is not a VisionConfig field ({', '.join(sorted(fields))})")
        try:
            values[key] = json.loads(value)
        except json.JSONDecodeError:
            raise SystemExit(f"--variant {text}: {key}={value!r} is not a JSON value") from None
    return name or "default", values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--target", choices=sorted(TARGETS), default=None,
                    help="what to place (default: goal for reach-v3, object otherwise)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--train-layouts", type=int, default=10)
    ap.add_argument("--test-layouts", type=int, default=50)
    ap.add_argument("--every", type=int, default=2, help="keep every N-th frame of an episode")
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--steps", type=int, default=1500, help="training steps per variant")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seeds", type=int, default=1, help="training seeds per variant")
    ap.add_argument("--radius", type=float, default=0.05)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--variant", action="append", default=None,
                    help="NAME:KEY=VALUE,... VisionConfig fields (JSON values); repeatable")
    ap.add_argument("--quick", action="store_true", help="10 test layouts, 200 steps: a smoke run")
    args = ap.parse_args(argv)
    if args.quick:
        args.test_layouts, args.steps = 10, 200
    torch.set_num_threads(args.threads)
    precision = resolve_precision("auto", torch.device("cpu"))
    target = args.target or ("goal" if args.task == "reach-v3" else "object")
    variants = [parse_variant(v) for v in (args.variant or ["default:"])]
    train = layout_frames(args.task, range(args.train_layouts), args.image_size, target, args.every, args.max_steps)
    test = layout_frames(args.task, range(10_000, 10_000 + args.test_layouts), args.image_size, target,
                         args.every, args.max_steps)
    out = {"benchmark": "localization", "task": args.task, "precision": precision.name, "target": target,
           "image_size": args.image_size,
           "train_layouts": args.train_layouts, "test_layouts": args.test_layouts,
           "train_frames": len(train[0]), "test_frames": len(test[0]), "steps": args.steps,
           "blind": scores(np.broadcast_to(train[1].mean(0), test[1].shape), test[1], args.radius),
           "variants": {}}
    for name, values in variants:
        runs = []
        for seed in range(args.seeds):
            start = time.perf_counter()
            model = train_probe(VisionConfig(**values), *train, args.steps, args.batch, seed, precision,
                                f"{name} seed {seed}")
            runs.append({"test": scores(predict(model, test[0], precision), test[1], args.radius),
                         "train": scores(predict(model, train[0], precision), train[1], args.radius),
                         "seconds": round(time.perf_counter() - start, 1)})
            print(f"{name} seed {seed}: {runs[-1]}", file=sys.stderr)
        out["variants"][name] = {"settings": values, "runs": runs,
                                 "test_within_radius_mean": round(float(np.mean([r["test"]["within_radius"] for r in runs])), 3),
                                 "test_error_cm_mean": round(float(np.mean([r["test"]["mean_error_cm"] for r in runs])), 2)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
