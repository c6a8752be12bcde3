"""`arpctl train`: options -> a resolved config -> a run folder -> Stage I and/or Stage II.

Evaluation during training (`--eval-every`) belongs to a later layer, so the caller passes
`make_evaluator(run_dir, cfg, meta, progress)`: it returns None (off) or an evaluator with
`due(epoch, total_epochs)`, `evaluate(policy, epoch) -> metrics`, `forget_from(epoch)` and
`close()`; arpctl.evaluate.rollout.make_evaluator builds the Meta-World one.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import shutil
from pathlib import Path
from typing import Any, Callable

import torch

from arpctl import __version__
from arpctl.config import RESUMABLE, RunConfig, to_dict
from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.fsutil import atomic_write_json
from arpctl.util.outpath import RUN, check_not_an_input, check_writable
from arpctl.util.output import print_json
from arpctl.train.options import build_config
from arpctl.train.run_folder import CONFIG, describe_run, format_run, load_tokenizer, read_run_config, stage_done
from arpctl.train.run_guard import COPY, FINGERPRINT, RunFolder, check_same_dataset, holds_run_files

log = logging.getLogger("arpctl")

STAGE_ONE_SECTIONS = ("tokenizer", "vision", "align")

# (run folder, config, dataset meta, progress) -> an evaluator for train_policy, or None
EvaluatorFactory = Callable[[Path, RunConfig, Any, bool], Any]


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


def _warn_stale_dataset(cfg: RunConfig) -> None:
    from arpctl.sources.metaworld import has_stale_first_frames

    if has_stale_first_frames(cfg.dataset):
        log.warning("%s: collected before arpctl showed each episode's own layout in its first frame (the "
                    "previous episode's drawer or goal is drawn there); collect it again (CHANGELOG)", cfg.dataset)


def _check_data(cfg: RunConfig, meta) -> None:
    if not meta.cameras and (cfg.align.weight > 0 or cfg.tokenizer.decoder == "obs-cond"):
        raise UsageError(f"{cfg.dataset}: the dataset has no camera images, but "
                         + ("alignment is on (use --align-weight 0)" if cfg.align.weight > 0
                            else "--decoder obs-cond needs them"))


def _on_top(run_dir: Path, args) -> bool:
    """--stage policy on the finished tokenizer of this run folder."""
    return args.stage == "policy" and stage_done(run_dir, "tokenizer") and not (run_dir / "policy").exists()


def _check_out(run_dir: Path, args) -> None:
    """What --out holds must fit --resume, --stage policy or --force; checked before the data is read,
    and again under the run's lock."""
    check_writable(run_dir)
    if (run_dir / CONFIG).is_file():
        if args.force and not RUN.written_by_arpctl(run_dir):
            raise ArpctlError(f"{run_dir}: its {CONFIG} was not written by arpctl; --force replaces only arpctl runs")
        if not (args.force or args.resume or _on_top(run_dir, args)):
            raise ArpctlError(f"{run_dir}: already a run (use --resume to continue it, --force to start again)")
    elif holds_run_files(run_dir):
        raise ArpctlError(f"{run_dir}: exists and is not an arpctl run (no {CONFIG}); "
                          "use another --out (--force replaces only arpctl runs)")
    elif args.stage == "policy" and not args.tokenizer_from:
        raise UsageError(f"--stage policy: {run_dir} has no finished tokenizer (train --stage tokenizer first, "
                         "or give --tokenizer-from RUN)")


def _prepare_run_dir(folder: RunFolder, args, cfg: RunConfig, meta, fingerprints: tuple[str, ...]) -> None:
    """Under the lock: reuse (--resume, --stage policy) or replace (--force) the run, or start it."""
    run_dir = folder.dir
    _check_out(run_dir, args)
    if args.force and holds_run_files(run_dir):
        log.info("%s: --force: deleting the run to start again", run_dir)
        folder.empty()
    if not (run_dir / CONFIG).is_file():
        folder.fresh = True
        return
    _, saved_meta, doc = read_run_config(run_dir)
    on_top = _on_top(run_dir, args)
    if saved_meta.action_dim != meta.action_dim:
        raise ArpctlError(f"{cfg.dataset}: action dimension {meta.action_dim} does not match the run's "
                          f"{saved_meta.action_dim} ({run_dir})")
    check_same_dataset(run_dir, doc, fingerprints, cfg.dataset, "--resume" if args.resume else "--stage policy")
    # on top of a finished tokenizer only Stage I must agree; a resumed run must agree in full
    sections = STAGE_ONE_SECTIONS if on_top and not args.resume else tuple(doc["config"])
    diffs = _config_differences({k: v for k, v in doc["config"].items() if k in sections},
                                {k: v for k, v in to_dict(cfg).items() if k in sections},
                                frozenset(RESUMABLE) | {"stage", "dataset"})
    if diffs:
        raise UsageError(f"{run_dir}: options differ from the run's config: {'; '.join(diffs)}")


def _write_config(run_dir: Path, cfg: RunConfig, meta, fingerprint: str) -> None:
    atomic_write_json(run_dir / CONFIG, {"arpctl_version": __version__, "dataset": cfg.dataset,
                                         FINGERPRINT: fingerprint, "config": to_dict(cfg),
                                         "dataset_meta": meta.to_dict()})


def _check_models_build(cfg: RunConfig, meta) -> None:
    """Build the networks once, untrained, so that their own checks fail before any work.

    (Each stage seeds torch before building its models, so this changes no result.)"""
    from arpctl.models import build_policy
    from arpctl.models.policy import SkillModel

    skill = SkillModel(cfg, meta) if cfg.policy != "bc" else None
    if cfg.stage in ("policy", "all"):
        build_policy(cfg, meta, skill)


def _check_tokenizer_source(source: Path, cfg: RunConfig, fingerprints: tuple[str, ...]) -> None:
    """--tokenizer-from: a finished Stage I, with this run's Stage I options, on this dataset."""
    src_cfg, _, doc = read_run_config(source)
    if not stage_done(source, "tokenizer"):
        raise ArpctlError(f"--tokenizer-from {source}: its tokenizer stage is not finished")
    check_same_dataset(source, doc, fingerprints, cfg.dataset, "--tokenizer-from")
    mine = to_dict(cfg)
    diffs = _config_differences({k: doc["config"][k] for k in STAGE_ONE_SECTIONS},
                                {k: mine[k] for k in STAGE_ONE_SECTIONS})
    for key in ("seed", "tokenizer_epochs", "lr", "history", "batch_size", "val_episodes", "steps_per_epoch"):
        if doc["config"]["train"][key] != mine["train"][key]:
            diffs.append(f"train.{key} (run: {doc['config']['train'][key]!r}, given: {mine['train'][key]!r})")
    if diffs:
        raise UsageError(f"--tokenizer-from {source}: its Stage I differs: {'; '.join(diffs)}")


def _copy_tokenizer(source: Path, run_dir: Path) -> None:
    target = run_dir / "tokenizer"
    if not target.exists():
        shutil.copytree(source / "tokenizer", run_dir / COPY)
        (run_dir / COPY).rename(target)
    # its Stage I curves belong to this run too; marked, so that no one counts their time as this run's
    from arpctl.train.loop import append_metrics
    from arpctl.util.jsonl import read_jsonl
    if not (run_dir / "metrics.jsonl").exists():
        for record in read_jsonl(source / "metrics.jsonl", bad_lines="skip"):
            if record.get("stage") == "tokenizer":
                append_metrics(run_dir, {**record, "copied_from": str(source)})


def _train_policy(run_dir: Path, cfg: RunConfig, ds, meta, split, evaluator, progress: bool, runtime) -> None:
    from arpctl.train.checkpoint import stage_state
    from arpctl.train.loop import train_policy

    skill = load_tokenizer(run_dir, cfg, meta) if cfg.policy != "bc" else None
    if evaluator is not None:
        evaluator.forget_from((stage_state(run_dir / "policy") or {}).get("epoch", 0) + 1)
    try:
        train_policy(run_dir, cfg, ds, meta, split, skill, evaluator, progress, runtime)
    finally:
        if evaluator is not None:
            evaluator.close()


def train_from_args(args: argparse.Namespace, make_evaluator: EvaluatorFactory) -> int:
    from arpctl.train.distributed import ranks_from_environment, shutdown
    from arpctl.train.runtime import resolve_runtime

    run_dir = Path(args.out)
    # every check that can refuse comes before any work (reading the data decodes its videos)
    if args.resume and args.force:
        raise UsageError("--resume and --force conflict: --resume continues the run in --out, --force deletes it")
    check_not_an_input(run_dir, [args.dataset, args.tokenizer_from])
    if ranks_from_environment().main:  # under torchrun, rank 0 alone touches the run folder
        RunFolder.tidy(run_dir)  # a stage checkpoint a kill left parked is back before the run is judged
    _check_out(run_dir, args)
    base = read_run_config(run_dir)[0] if args.resume and (run_dir / CONFIG).is_file() else None
    cfg = build_config(args, base)
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    runtime = resolve_runtime(cfg)  # a bad device or precision fails here; joins torchrun's process group
    try:
        return _train(args, cfg, run_dir, runtime, make_evaluator)
    finally:
        shutdown()


def _train(args, cfg: RunConfig, run_dir: Path, runtime, make_evaluator: EvaluatorFactory) -> int:
    from arpctl.data.fingerprint import dataset_fingerprints
    from arpctl.data.meta import DatasetMeta
    from arpctl.train.distributed import barrier, on_main
    from arpctl.train.loop import split_episodes, train_tokenizer

    ranks, device = runtime.ranks, runtime.device
    ds = on_main(ranks, lambda: _open_dataset(cfg), device)  # rank 0 decodes the video cache; the others find it
    if not ranks.main:
        ds = _open_dataset(cfg)
    meta = DatasetMeta.from_dataset(ds)
    _check_data(cfg, meta)
    _check_models_build(cfg, meta)
    if ranks.main:
        _warn_stale_dataset(cfg)
    progress = not args.no_progress and ranks.main

    def check_sources():
        fingerprints = dataset_fingerprints(cfg.dataset)  # a run stores the first, a check accepts either
        if args.tokenizer_from:
            _check_tokenizer_source(Path(args.tokenizer_from), cfg, fingerprints)
        return fingerprints

    # rank 0 evaluates (and writes eval.jsonl) while the others wait at the epoch's barrier
    evaluator = on_main(ranks, lambda: make_evaluator(run_dir, cfg, meta, progress)
                        if cfg.stage in ("policy", "all") else None, device)
    fingerprints = on_main(ranks, check_sources, device)

    def start(stack: contextlib.ExitStack) -> None:
        folder = stack.enter_context(RunFolder(run_dir))  # rank 0 holds the lock to the end
        _prepare_run_dir(folder, args, cfg, meta, fingerprints)
        _write_config(run_dir, cfg, meta, fingerprints[0])
        if args.tokenizer_from:
            _copy_tokenizer(Path(args.tokenizer_from), run_dir)

    with contextlib.ExitStack() as stack:
        on_main(ranks, lambda: start(stack), device)
        split = split_episodes(ds, cfg.train.val_episodes)
        log.info("%s: %d train / %d held-out episodes, %d samples", cfg.dataset, len(split.train_episodes),
                 len(split.val_episodes), len(split.train))
        uses_tokenizer = cfg.policy != "bc"
        if uses_tokenizer and cfg.stage in ("tokenizer", "all") and not stage_done(run_dir, "tokenizer"):
            train_tokenizer(run_dir, cfg, ds, meta, split, progress, runtime)
        if cfg.stage in ("policy", "all"):
            _train_policy(run_dir, cfg, ds, meta, split, evaluator, progress, runtime)
        barrier(ranks)
    if not ranks.main:
        return 0
    if not args.no_plot:
        from arpctl.train.curves import plot_training_curves
        plot_training_curves({run_dir.name: run_dir}, run_dir / "curves.png")
    summary = describe_run(run_dir)
    if args.json:
        print_json(summary)
    else:
        print(format_run(summary))
    return 0
