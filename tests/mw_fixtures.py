"""Shared for the training, evaluation and ablation tests: tiny models and real Meta-World demos."""

from pathlib import Path

TASK = "button-press-topdown-v3"

# Tiny networks so that a test trains in seconds; the real defaults are exercised by benchmarks.
TINY = ["--set", "tokenizer.width=32", "--set", "tokenizer.encoder_layers=1", "--set", "tokenizer.decoder_layers=1",
        "--set", "tokenizer.vq_dim=16", "--set", "prior.dim=32", "--set", "prior.layers=1", "--set", "prior.heads=2",
        "--set", "vision.channels=[8,16]", "--set", "vision.visual_dim=32", "--set", "vision.state_dim_hidden=16",
        "--set", "head.hidden=32", "--set", "head.layers=2", "--set", "head.ddpm_train_steps=10",
        "--set", "head.ddpm_infer_steps=10", "--set", "align.proj_dim=16",
        "--batch-size", "16", "--no-progress", "--no-plot"]

# Tiny networks as `--set=` options, for ablations (which pass them to every cell).
TINY_SET = [f"--set={kv}" for kv in (
    "tokenizer.width=32", "tokenizer.encoder_layers=1", "tokenizer.decoder_layers=1", "prior.dim=32",
    "prior.layers=1", "prior.heads=2", "vision.channels=[8,16]", "vision.visual_dim=32",
    "vision.state_dim_hidden=16", "head.hidden=32", "head.layers=2", "align.proj_dim=16",
    "train.batch_size=16", "train.steps_per_epoch=2")]


def collect_demos(root: Path, episodes: int = 3, image_size: int = 32) -> Path:
    from arpctl.sources.metaworld import collect_metaworld

    out = root / "mw"
    collect_metaworld([TASK], episodes, out, seed=0, image_size=image_size, progress=False)
    return out


def train_tiny(root: Path, *options: str) -> tuple[Path, Path]:
    """Demos collected in `root`, and a TINY run trained on them: (dataset, run folder)."""
    from arpctl.cli import main

    demos = collect_demos(root)
    run = root / "run"
    assert main(["train", str(demos), "--out", str(run), *TINY, *options]) == 0
    return demos, run
