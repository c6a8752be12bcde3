"""`arpctl train`: options -> a resolved config -> a run folder -> Stage I and/or Stage II.

Evaluation during training (`--eval-every`) belongs to a later layer, so the caller passes
`make_evaluator(run_dir, cfg, meta, progress)`: it returns None (off) or an evaluator with
`due(epoch, total_epochs)`, `evaluate(policy, epoch) -> metrics`, `forget_from(epoch)` and
`close()`; arpctl.evaluate.rollout.make_evaluator builds the Meta-World one.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path
from typing import Any, Callable

import torch

from arpctl import __version__
from arpctl.config import FLAGS, RESUMABLE, RunConfig, apply_override, to_dict
from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.fsutil import atomic_write_json
from arpctl.util.output import print_json
from arpctl.train.devices import resolve_precision
from arpctl.train.run_folder import CONFIG, describe_run, format_run, load_tokenizer, read_run_config, stage_done

log = logging.getLogger("arpctl")

STAGE_ONE_SECTIONS = ("tokenizer", "vision", "align")

# (run folder, config, dataset meta, progress) -> an evaluator for train_policy, or None
EvaluatorFactory = Callable[[Path, RunConfig, Any, bool], Any]


def build_config(args: argparse.Namespace, base: RunConfig | None = None) -> RunConfig:
    cfg = base or RunConfig()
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


def _flatten(doc: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in doc.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
    return flat


def _config_differences(saved: dict, given: dict, ignore: frozenset = frozenset()) -> list[str]:
    saved_flat, given_flat = _flatten(saved), _flatten(given)
    return [f"{key} (run: {saved_flat[key]!r}, given: {value!r})" for key, value in given_flat.items()
            if key not in ignore and key in saved_flat and saved_flat[key] != value]


def _open_dataset(cfg: RunConfig):
    from arpctl.data.reader import ChunkDataset

    return ChunkDataset(cfg.dataset, horizon=cfg.tokenizer.horizon, history=cfg.train.history)


def _check_data(cfg: RunConfig, meta) -> None:
    if not meta.cameras and (cfg.align.weight > 0 or cfg.tokenizer.decoder == "obs-cond"):
        raise UsageError(f"{cfg.dataset}: the dataset has no camera images, but "
                         + ("alignment is on (use --align-weight 0)" if cfg.align.weight > 0
                            else "--decoder obs-cond needs them"))


def _prepare_run_dir(run_dir: Path, args, cfg: RunConfig, meta) -> RunConfig:
    """Create, reuse (--resume, --stage policy) or replace (--force) the run folder; returns the config to use."""
    if run_dir.exists() and args.force:
        shutil.rmtree(run_dir)
    if (run_dir / CONFIG).is_file():
        saved_cfg, saved_meta, doc = read_run_config(run_dir)
        on_top = args.stage == "policy" and stage_done(run_dir, "tokenizer") and not (run_dir / "policy").exists()
        if not (args.resume or on_top):
            raise ArpctlError(f"{run_dir}: already a run (use --resume to continue it, --force to start again)")
        if saved_meta.action_dim != meta.action_dim:
            raise ArpctlError(f"{cfg.dataset}: action dimension {meta.action_dim} does not match the run's "
                              f"{saved_meta.action_dim} ({run_dir})")
        # on top of a finished tokenizer only Stage I must agree; a resumed run must agree in full
        sections = STAGE_ONE_SECTIONS if on_top and not args.resume else tuple(doc["config"])
        diffs = _config_differences({k: v for k, v in doc["config"].items() if k in sections},
                                    {k: v for k, v in to_dict(cfg).items() if k in sections},
                                    frozenset(RESUMABLE) | {"stage", "dataset"})
        if diffs:
            raise UsageError(f"{run_dir}: options differ from the run's config: {'; '.join(diffs)}")
        return cfg
    if run_dir.exists() and any(run_dir.iterdir()):
        raise ArpctlError(f"{run_dir}: exists and is not an arpctl run (use --force to replace it)")
    if args.stage == "policy" and not args.tokenizer_from:
        raise UsageError(f"--stage policy: {run_dir} has no finished tokenizer (train --stage tokenizer first, "
                         "or give --tokenizer-from RUN)")
    return cfg


def _write_config(run_dir: Path, cfg: RunConfig, meta) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / CONFIG, {"arpctl_version": __version__, "dataset": cfg.dataset,
                                         "config": to_dict(cfg), "dataset_meta": meta.to_dict()})


def _copy_tokenizer(source: Path, run_dir: Path, cfg: RunConfig) -> None:
    src_cfg, _, doc = read_run_config(source)
    if not stage_done(source, "tokenizer"):
        raise ArpctlError(f"--tokenizer-from {source}: its tokenizer stage is not finished")
    mine = to_dict(cfg)
    diffs = _config_differences({k: doc["config"][k] for k in STAGE_ONE_SECTIONS},
                                {k: mine[k] for k in STAGE_ONE_SECTIONS})
    for key in ("seed", "tokenizer_epochs", "lr", "history", "batch_size", "val_episodes", "steps_per_epoch"):
        if doc["config"]["train"][key] != mine["train"][key]:
            diffs.append(f"train.{key} (run: {doc['config']['train'][key]!r}, given: {mine['train'][key]!r})")
    if diffs:
        raise UsageError(f"--tokenizer-from {source}: its Stage I differs: {'; '.join(diffs)}")
    target = run_dir / "tokenizer"
    if not target.exists():
        shutil.copytree(source / "tokenizer", run_dir / ".tokenizer.copy")
        (run_dir / ".tokenizer.copy").rename(target)
    # its Stage I curves belong to this run too
    from arpctl.train.loop import append_metrics
    from arpctl.util.jsonl import read_jsonl
    if not (run_dir / "metrics.jsonl").exists():
        for record in read_jsonl(source / "metrics.jsonl", bad_lines="skip"):
            if record.get("stage") == "tokenizer":
                append_metrics(run_dir, record)


def train_from_args(args: argparse.Namespace, make_evaluator: EvaluatorFactory) -> int:
    from arpctl.data.meta import DatasetMeta
    from arpctl.train.loop import split_episodes, train_policy, train_tokenizer

    run_dir = Path(args.out)
    base = read_run_config(run_dir)[0] if args.resume and (run_dir / CONFIG).is_file() else None
    cfg = build_config(args, base)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    resolve_precision(cfg.train.precision, torch.device("cpu"))  # a bad choice fails before the run folder exists
    ds = _open_dataset(cfg)
    meta = DatasetMeta.from_dataset(ds)
    _check_data(cfg, meta)
    cfg = _prepare_run_dir(run_dir, args, cfg, meta)
    _write_config(run_dir, cfg, meta)
    progress = not args.no_progress
    split = split_episodes(ds, cfg.train.val_episodes)
    log.info("%s: %d train / %d held-out episodes, %d samples", cfg.dataset, len(split.train_episodes),
             len(split.val_episodes), len(split.train))

    if args.tokenizer_from:
        _copy_tokenizer(Path(args.tokenizer_from), run_dir, cfg)
    uses_tokenizer = cfg.policy != "bc"
    if uses_tokenizer and cfg.stage in ("tokenizer", "all") and not stage_done(run_dir, "tokenizer"):
        train_tokenizer(run_dir, cfg, ds, meta, split, progress)
    if cfg.stage in ("policy", "all"):
        skill = load_tokenizer(run_dir, cfg, meta) if uses_tokenizer else None
        evaluator = make_evaluator(run_dir, cfg, meta, progress)
        if evaluator is not None:
            from arpctl.train.checkpoint import stage_state
            evaluator.forget_from((stage_state(run_dir / "policy") or {}).get("epoch", 0) + 1)
        try:
            train_policy(run_dir, cfg, ds, meta, split, skill, evaluator, progress)
        finally:
            if evaluator is not None:
                evaluator.close()
    if not args.no_plot:
        from arpctl.train.curves import plot_training_curves
        plot_training_curves({run_dir.name: run_dir}, run_dir / "curves.png")
    summary = describe_run(run_dir)
    if args.json:
        print_json(summary)
    else:
        print(format_run(summary))
    return 0
