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


def collect_demos(root: Path, episodes: int = 3, image_size: int = 32) -> Path:
    from arpctl.sources.metaworld import collect_metaworld

    out = root / "mw"
    collect_metaworld([TASK], episodes, out, seed=0, image_size=image_size, progress=False)
    return out
