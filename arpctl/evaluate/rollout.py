"""Policy x environment -> per-episode records and a summary; periodic evaluation during training.

The policy plans a chunk of H actions, the first `execute_steps` are executed, then it re-plans.
Only the frames the policy looks at are rendered (rendering dominates the cost), unless a video
is being recorded.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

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


def run_episode(policy, env, task_index: int, seed: int, execute_steps: int,
                generator: torch.Generator | None = None, record_video: bool = False) -> dict:
    if execute_steps < 1:
        raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")  # 0 would re-plan forever
    cameras = policy.meta.cameras
    window = ObservationWindow(policy.cfg.train.history, cameras)
    obs = env.reset(seed=seed)
    window.reset(obs)
    frames = [obs["images"][cameras[0]]] if record_video else []
    steps, success, reward_sum, done = 0, False, 0.0, False
    while not done:
        chunk = policy.act(window.batch(task_index), generator=generator)[0][:execute_steps]
        for k, action in enumerate(chunk):
            # render only the frames the next plan looks at (or the video needs): rendering dominates
            look = k == len(chunk) - 1 or window.history > 1
            obs, reward, done, info = env.step(np.clip(action, -1.0, 1.0), render=look or record_video)
            steps += 1
            reward_sum += float(reward)
            success = success or bool(info.get("success", False))
            if record_video:
                frames.append(obs["images"][cameras[0]])
            if look:
                window.push(obs)
            if done:
                break
    return {"seed": seed, "success": success, "length": steps, "return": round(reward_sum, 3),
            "frames": frames}


def summarize(records: list[dict]) -> dict:
    n = len(records)
    return {"episodes": n,
            "success_rate": sum(r["success"] for r in records) / n if n else 0.0,
            "mean_length": float(np.mean([r["length"] for r in records])) if n else 0.0}


def evaluate_policy(policy, env, task: str, episodes: int, seed: int, execute_steps: int,
                    video_dir: Path | None = None, progress: bool = True) -> Iterator[dict]:
    """Yields one record per episode (without frames); writes videos when video_dir is given."""
    task_index = task_index_of(policy, task)
    generator = torch.Generator().manual_seed(seed)
    policy.eval()
    with Progress(episodes, f"eval {task}", unit="ep", enabled=progress) as bar:
        successes = 0
        for i in range(episodes):
            record = run_episode(policy, env, task_index, EVAL_SEED_OFFSET + seed * 1000 + i, execute_steps,
                                 generator, record_video=video_dir is not None)
            frames = record.pop("frames")
            if video_dir is not None:
                from arpctl.data.video import write_video
                path = Path(video_dir) / f"{task}-ep{i:03d}-{'success' if record['success'] else 'fail'}.mp4"
                write_video(path, np.stack(frames), fps=30)
                record["video"] = str(path)
            successes += record["success"]
            bar.update(1, success=f"{successes}/{i + 1}")
            yield {"episode": i, "task": task, **record}


class PeriodicEvaluator:
    """Meta-World evaluation every N policy epochs (and after the last), logged to RUN/eval.jsonl."""

    def __init__(self, run_dir: Path, task: str, every: int, episodes: int, seed: int, execute_steps: int,
                 env_factory, progress: bool = True):
        self.path = Path(run_dir) / EVAL_FILE
        self.task, self.every, self.episodes, self.seed = task, every, episodes, seed
        self.execute_steps, self.env_factory, self.progress = execute_steps, env_factory, progress
        self.env = None

    def due(self, epoch: int, total_epochs: int) -> bool:
        return self.every > 0 and (epoch % self.every == 0 or epoch == total_epochs)

    def history(self, before_epoch: int | None = None) -> list[dict]:
        records = read_jsonl(self.path)
        return [r for r in records if before_epoch is None or r["epoch"] < before_epoch]

    def forget_from(self, epoch: int) -> None:
        """On resume: drop evaluations of epochs that will be trained again."""
        kept = self.history(before_epoch=epoch)
        atomic_write_bytes(self.path, "".join(json.dumps(r) + "\n" for r in kept).encode())

    def evaluate(self, policy, epoch: int) -> dict:
        if self.env is None:
            # one simulator per process, reused: a second EGL context is the black-frame pitfall
            self.env = self.env_factory(self.task)
        records = list(evaluate_policy(policy, self.env, self.task, self.episodes, self.seed,
                                       self.execute_steps, progress=self.progress))
        # the per-episode outcomes (in evaluation-seed order) are what ablation tables bootstrap
        summary = {"epoch": epoch, "task": self.task, **summarize(records),
                   "successes": [int(r["success"]) for r in records]}
        with open(self.path, "a") as f:
            f.write(json.dumps(summary) + "\n")
        rates = [r["success_rate"] for r in self.history()]
        return {"success_rate": summary["success_rate"], "score_top5": top5_score(rates)}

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
    return PeriodicEvaluator(run_dir, task, cfg.train.eval_every, cfg.train.eval_episodes, cfg.train.seed,
                             cfg.train.execute_steps, metaworld_env_factory(meta), progress)
