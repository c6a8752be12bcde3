"""`arpctl eval`: load a finished run, then roll it out in Meta-World or score it offline."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.options import check_at_least
from arpctl.util.output import print_json, print_jsonl
from arpctl.train.run_folder import load_policy, read_run_config, stage_done

log = logging.getLogger("arpctl")


def load_finished_policy(run_dir: Path, device: str = "cpu"):
    """The run's policy on `device` (auto|cpu|cuda|cuda:N), wherever it was trained."""
    from arpctl.config import check_device_name
    from arpctl.train.devices import resolve_device

    check_device_name(device)
    where = resolve_device(device)  # before loading: no CUDA is a one-line error
    cfg, meta, _ = read_run_config(run_dir)
    if not stage_done(run_dir, "policy"):
        raise ArpctlError(f"{run_dir}: the policy stage is not finished (train it, or --resume the run)")
    return cfg, meta, load_policy(run_dir, cfg, meta).to(where)


def evaluate_in_metaworld(args, run_dir: Path, cfg, meta, policy) -> int:
    from arpctl.envs.metaworld import check_task, metaworld_env_factory
    from arpctl.evaluate.rollout import evaluate_policy, open_envs, summarize, task_index_of

    task = args.task or (meta.tasks[0] if len(meta.tasks) == 1 else None)
    if task is None:
        raise UsageError(f"--task: the run was trained on several tasks ({', '.join(meta.tasks)}); name one")
    if not meta.cameras:
        raise UsageError(f"{run_dir}: the run was trained without images; Meta-World evaluation needs them")
    video_dir = None if args.video is None else Path(args.video or run_dir / "videos")
    task_index_of(policy, check_task(task))  # a bad task fails before any simulator starts
    env = open_envs(metaworld_env_factory(meta), task, args.eval_workers)
    try:
        records = []
        for record in evaluate_policy(policy, env, task, args.episodes, args.seed,
                                      args.execute_steps or cfg.train.execute_steps, video_dir,
                                      progress=not args.no_progress):
            records.append(record)
            print_jsonl(record)
    finally:
        env.close()
    summary = {"summary": True, "run": str(run_dir), "task": task, "seed": args.seed, **summarize(records)}
    print_jsonl(summary)
    print(f"{task}: success {sum(r['success'] for r in records)}/{len(records)} "
          f"({summary['success_rate']:.1%}), mean length {summary['mean_length']:.0f}", file=sys.stderr)
    return 0


def evaluate_offline(args, run_dir: Path, cfg, meta, policy) -> int:
    import numpy as np

    from arpctl.data.reader import ChunkDataset
    from arpctl.evaluate.rollout import policy_device
    from arpctl.train.loop import evaluate_in_batches, split_episodes

    ds = ChunkDataset(args.dataset, horizon=cfg.tokenizer.horizon, history=cfg.train.history)
    shapes = {c: list(ds.image_shapes[c]) for c in ds.cameras}
    if ds.action_dim != meta.action_dim or shapes != meta.image_shapes:
        raise ArpctlError(f"{args.dataset}: action dim {ds.action_dim} / cameras {shapes} do not match "
                          f"the run's {meta.action_dim} / {meta.image_shapes}")
    same_data = Path(args.dataset).resolve() == Path(cfg.dataset).resolve()
    if same_data and not args.all_episodes:
        split = split_episodes(ds, cfg.train.val_episodes)
        ids, episodes = split.val, split.val_episodes
        if not len(ids):
            raise UsageError(f"{run_dir}: trained without held-out episodes (val_episodes=0); "
                             "pass --all-episodes to score the training episodes")
    else:
        ids, episodes = np.arange(len(ds)), sorted(set(np.asarray(ds.episode_index_of_sample).tolist()))
    metrics = evaluate_in_batches(policy.evaluate, ds, ids, 256, policy_device(policy))
    print_json({"run": str(run_dir), "dataset": str(args.dataset), "episodes": episodes,
                "samples": int(len(ids)), **metrics})
    return 0


def check_eval_options(args: argparse.Namespace) -> None:
    """Usage errors before the run is read (0 actions executed per plan would re-plan forever)."""
    check_at_least("--episodes", args.episodes, 1)
    check_at_least("--seed", args.seed, 0)
    check_at_least("--eval-workers", args.eval_workers, 0)
    check_at_least("--execute-steps", args.execute_steps, 1)


def check_execute_steps(steps: int | None, horizon: int) -> None:
    """Once the run is read: a plan cannot execute more actions than its chunk holds."""
    if steps is not None and steps > horizon:
        raise UsageError(f"--execute-steps: expected 1..{horizon} (the run's chunk length), got {steps}")


def evaluate_run(args: argparse.Namespace) -> int:
    run_dir = Path(args.run)
    check_eval_options(args)
    cfg, meta, policy = load_finished_policy(run_dir, args.device)
    check_execute_steps(args.execute_steps, cfg.tokenizer.horizon)
    if args.dataset:
        return evaluate_offline(args, run_dir, cfg, meta, policy)
    return evaluate_in_metaworld(args, run_dir, cfg, meta, policy)
