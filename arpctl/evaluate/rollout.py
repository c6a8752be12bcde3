"""Policy x environment -> per-episode records and a summary; periodic evaluation during training.

The policy plans a chunk of H actions, the first `execute_steps` are executed, then it re-plans.
Only the frames the policy looks at are rendered (rendering dominates the cost), unless a video
is being recorded.
"""

from __future__ import annotations

import json
import os
from collections import deque
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from arpctl.evaluate.workers import ChunkResult, EvalWorkers, execute_chunk
from arpctl.train.devices import to_device
from arpctl.train.run_folder import EVAL_FILE, top5_score
from arpctl.util.errors import UsageError
from arpctl.util.fsutil import atomic_write_bytes
from arpctl.util.jsonl import read_jsonl
from arpctl.util.progress import Progress

# evaluation seeds start far from the seeds demos are collected on, so no episode is a training one
EVAL_SEED_OFFSET = 100_000


def task_index_of(policy, task: str) -> int:
    tasks = policy.meta.tasks
    if task not in tasks:
        raise UsageError(f"--task {task!r}: the policy was trained on {', '.join(tasks)}")
    return tasks.index(task)


class ObservationWindow:
    """The last h observations, as a batch of one; filled with the first frame at reset (as the reader clamps)."""

    def __init__(self, history: int, cameras: list[str]):
        self.history, self.cameras = history, cameras
        self.frames: deque = deque(maxlen=history)

    def reset(self, obs: dict) -> None:
        self.frames.clear()
        for _ in range(self.history):
            self.frames.append(obs)

    def push(self, obs: dict) -> None:
        self.frames.append(obs)

    def batch(self, task_index: int) -> dict:
        images = {c: torch.from_numpy(np.stack([f["images"][c] for f in self.frames])[None]) for c in self.cameras}
        states = torch.from_numpy(np.stack([f["state"] for f in self.frames]).astype(np.float32)[None])
        return {"images": images, "states": states, "task_index": torch.tensor([task_index])}


def episode_seed(seed: int, episode: int) -> int:
    return EVAL_SEED_OFFSET + seed * 1000 + episode


class Episode:
    """One rollout in progress: its observation window, its counters, its video frames."""

    def __init__(self, index: int, seed: int, obs: dict, history: int, cameras: list[str], record_video: bool,
                 device: torch.device):
        self.index, self.seed, self.camera, self.record_video = index, seed, cameras[0], record_video
        self.window = ObservationWindow(history, cameras)
        self.window.reset(obs)
        # each episode samples from its own generator: the same actions however episodes are batched
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.frames = [obs["images"][self.camera]] if record_video else []
        self.steps, self.success, self.reward_sum, self.done = 0, False, 0.0, False

    def absorb(self, result: ChunkResult) -> None:
        for reward in result.rewards:
            self.steps += 1
            self.reward_sum += reward
        self.success = self.success or result.success
        self.done = result.done
        self.frames += result.frames
        for obs in result.looked:
            self.window.push(obs)

    def record(self) -> dict:
        return {"seed": self.seed, "success": self.success, "length": self.steps,
                "return": round(self.reward_sum, 3), "frames": self.frames}


def policy_device(policy) -> torch.device:
    return next(policy.parameters()).device


def run_episode(policy, env, task_index: int, seed: int, execute_steps: int, record_video: bool = False,
                index: int = 0) -> dict:
    """One episode in this process's environment, planned one observation at a time."""
    device = policy_device(policy)
    episode = Episode(index, seed, env.reset(seed=seed), policy.cfg.train.history, policy.meta.cameras,
                      record_video, device)
    while not episode.done:
        chunk = policy.act(to_device(episode.window.batch(task_index), device), generator=episode.generator)[0]
        episode.absorb(execute_chunk(env, chunk[:execute_steps], episode.window.history, episode.camera,
                                     record_video))
    return episode.record()


def _batch_of(batches: list[dict]) -> dict:
    return {"images": {c: torch.cat([b["images"][c] for b in batches]) for c in batches[0]["images"]},
            "states": torch.cat([b["states"] for b in batches]),
            "task_index": torch.cat([b["task_index"] for b in batches])}


def _episodes_in_workers(policy, workers: EvalWorkers, task_index: int, seeds: list[int], execute_steps: int,
                         record_video: bool) -> Iterator[dict]:
    """Episodes on N workers at once; every running episode is planned in one policy batch.

    A policy that samples plans each episode alone with the episode's own generator, so that the
    draws are those of a serial run. Yields records in episode order.
    """
    device = policy_device(policy)
    history, cameras = policy.cfg.train.history, policy.meta.cameras
    pending = list(enumerate(seeds))
    running: dict[int, Episode] = {}          # worker -> its episode
    finished: dict[int, dict] = {}
    next_out = 0
    while pending or running:
        starting = []
        for w in range(workers.count):
            if w not in running and pending:
                index, seed = pending.pop(0)
                workers.send_reset(w, seed)
                starting.append((w, index, seed))
        for w, index, seed in starting:
            running[w] = Episode(index, seed, workers.receive(w), history, cameras, record_video, device)
        order = sorted(running)
        batches = [running[w].window.batch(task_index) for w in order]
        if policy.samples_actions:
            chunks = [policy.act(to_device(b, device), generator=running[w].generator)[0]
                      for w, b in zip(order, batches)]
        else:
            chunks = list(policy.act(to_device(_batch_of(batches), device)))
        for w, chunk in zip(order, chunks):
            workers.send_chunk(w, chunk[:execute_steps], history, cameras[0], record_video)
        for w in order:
            episode = running[w]
            episode.absorb(workers.receive(w))
            if episode.done:
                finished[episode.index] = episode.record()
                del running[w]
        while next_out in finished:
            yield finished.pop(next_out)
            next_out += 1


def summarize(records: list[dict]) -> dict:
    n = len(records)
    return {"episodes": n,
            "success_rate": sum(r["success"] for r in records) / n if n else 0.0,
            "mean_length": float(np.mean([r["length"] for r in records])) if n else 0.0,
            # the episodes' reward, which tells apart two policies that both fail every episode
            "mean_return": round(float(np.mean([r["return"] for r in records])), 3) if n else 0.0}


def evaluate_policy(policy, env, task: str, episodes: int, seed: int, execute_steps: int,
                    video_dir: Path | None = None, progress: bool = True) -> Iterator[dict]:
    """Yields one record per episode (without frames); writes videos when video_dir is given.

    `env` is an environment (episodes one after another here) or EvalWorkers (in parallel there);
    both give the same records for the same seed.
    """
    if execute_steps < 1:
        raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")  # 0 would re-plan forever
    task_index = task_index_of(policy, task)
    policy.eval()
    seeds = [episode_seed(seed, i) for i in range(episodes)]
    record_video = video_dir is not None
    if isinstance(env, EvalWorkers):
        stream = _episodes_in_workers(policy, env, task_index, seeds, execute_steps, record_video)
    else:
        stream = (run_episode(policy, env, task_index, s, execute_steps, record_video, i) for i, s in enumerate(seeds))
    with Progress(episodes, f"eval {task}", unit="ep", enabled=progress) as bar:
        successes = 0
        for i, record in enumerate(stream):
            frames = record.pop("frames")
            if video_dir is not None:
                from arpctl.data.video import write_video
                path = Path(video_dir) / f"{task}-ep{i:03d}-{'success' if record['success'] else 'fail'}.mp4"
                write_video(path, np.stack(frames), fps=30)
                record["video"] = str(path)
            successes += record["success"]
            bar.update(1, success=f"{successes}/{i + 1}")
            yield {"episode": i, "task": task, **record}


def open_envs(env_factory, task: str, workers: int):
    """N simulator worker processes, or (0 or 1) one environment in this process."""
    return EvalWorkers(env_factory, task, workers) if workers > 1 else env_factory(task)


class EvaluationLog:
    """RUN/eval.jsonl: one summary line per evaluation during training, in epoch order."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / EVAL_FILE

    def history(self, before_epoch: int | None = None) -> list[dict]:
        records = read_jsonl(self.path)
        return [r for r in records if before_epoch is None or r["epoch"] < before_epoch]

    def forget_from(self, epoch: int) -> None:
        """On resume: drop evaluations of epochs that will be trained again."""
        kept = self.history(before_epoch=epoch)
        atomic_write_bytes(self.path, "".join(json.dumps(r) + "\n" for r in kept).encode())

    def append(self, summary: dict) -> dict:
        """Log one evaluation; returns its rate and the run's top-5 score so far."""
        with open(self.path, "a") as f:
            f.write(json.dumps(summary) + "\n")
        rates = [r["success_rate"] for r in self.history()]
        return {"success_rate": summary["success_rate"], "score_top5": top5_score(rates)}


def evaluation_summary(policy, env, task: str, epoch: int, episodes: int, seed: int, execute_steps: int,
                       progress: bool = True) -> dict:
    """One evaluation during training, as its eval.jsonl line."""
    records = list(evaluate_policy(policy, env, task, episodes, seed, execute_steps, progress=progress))
    # the per-episode outcomes (in evaluation-seed order) are what ablation tables bootstrap
    return {"epoch": epoch, "task": task, **summarize(records), "successes": [int(r["success"]) for r in records]}


class PeriodicEvaluator:
    """Meta-World evaluation every N policy epochs (and after the last), logged to RUN/eval.jsonl.

    It evaluates in the training process, which waits; BackgroundEvaluator (background.py) is the
    same evaluations in a process of their own while training goes on."""

    def __init__(self, run_dir: Path, task: str, every: int, episodes: int, seed: int, execute_steps: int,
                 env_factory, progress: bool = True, workers: int = 0):
        self.log = EvaluationLog(run_dir)
        self.task, self.every, self.episodes, self.seed = task, every, episodes, seed
        self.execute_steps, self.env_factory, self.progress = execute_steps, env_factory, progress
        self.workers = workers
        self.env = None

    def due(self, epoch: int, total_epochs: int) -> bool:
        return self.every > 0 and (epoch % self.every == 0 or epoch == total_epochs)

    def forget_from(self, epoch: int) -> None:
        self.log.forget_from(epoch)

    def evaluate(self, policy, epoch: int) -> dict:
        if self.env is None:
            # one simulator per process, reused: a second EGL context is the black-frame pitfall
            self.env = open_envs(self.env_factory, self.task, self.workers)
        return self.log.append(evaluation_summary(policy, self.env, self.task, epoch, self.episodes, self.seed,
                                                  self.execute_steps, self.progress))

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def make_evaluator(run_dir: Path, cfg, meta, progress: bool) -> PeriodicEvaluator | None:
    """The evaluator `arpctl train` runs during Stage II (`--eval-every`), or None when that is off."""
    from arpctl.envs.metaworld import check_task, metaworld_env_factory

    if cfg.train.eval_every <= 0:
        return None
    task = cfg.train.eval_task or (meta.tasks[0] if len(meta.tasks) == 1 else "")
    if not task:
        raise UsageError("--eval-every: the dataset has several tasks; name one with --eval-task")
    if task not in meta.tasks:
        raise UsageError(f"--eval-task {task!r}: the dataset's tasks are {', '.join(meta.tasks)}")
    check_task(task)
    if evaluates_in_background(cfg):
        from arpctl.evaluate.background import BackgroundEvaluator

        return BackgroundEvaluator(run_dir, cfg, meta, task, metaworld_env_factory(meta), progress)
    return PeriodicEvaluator(run_dir, task, cfg.train.eval_every, cfg.train.eval_episodes, cfg.train.seed,
                             cfg.train.execute_steps, metaworld_env_factory(meta), progress,
                             cfg.train.eval_workers)


def available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def evaluates_in_background(cfg) -> bool:
    """train.eval_async: on, off, or auto = where the evaluations get cores of their own: training on
    the CPU at `threads` threads with at least as many cores again, one simulator, not under torchrun."""
    mode = cfg.train.eval_async
    if mode != "auto":
        return mode == "on"
    from arpctl.train.devices import resolve_device
    from arpctl.train.distributed import ranks_from_environment

    threads = cfg.train.threads
    return (threads > 0 and available_cores() >= 2 * threads and cfg.train.eval_workers <= 1
            and not ranks_from_environment().active and resolve_device(cfg.train.device).type == "cpu")
