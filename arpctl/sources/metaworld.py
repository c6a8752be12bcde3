"""Scripted-expert demonstrations on Meta-World, as Episodes, and `collect_metaworld`.

A demo ends EXTRA_STEPS steps after the first success (QueST/LeRobot demos stop at success;
the extra steps keep the last action chunks meaningful instead of all padding). Demos whose
expert never succeeds within max_steps are dropped; the collector tries the next seed.
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from arpctl.data.episode import Episode
from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.fsutil import read_json
from arpctl.util.options import check_at_least

log = logging.getLogger("arpctl")

EXTRA_STEPS = 10
# In a collected dataset's provenance: its first frames show each episode's own layout (MetaWorldEnv.reset
# settles Meta-World's reset). Datasets without it were collected before, with the previous layout's.
SETTLED_RESET = "settled_reset"
ROBOT_TYPE = "sawyer"
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper",
               "prev_hand_x", "prev_hand_y", "prev_hand_z", "prev_gripper"]


def max_attempts(episodes: int) -> int:
    """Seeds tried per task before giving up: the experts fail on a few layouts."""
    return 2 * episodes + 10


def expert_policy(task: str):
    from metaworld.policies import ENV_POLICY_MAP

    from arpctl.envs.metaworld import check_task

    check_task(task)
    # The experts' gains saturate on purpose (the env clips); metaworld warns at every step.
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high",
                            module="metaworld")
    if task not in ENV_POLICY_MAP:
        raise UsageError(f"Meta-World task {task!r} has no scripted expert in metaworld.policies")
    return ENV_POLICY_MAP[task]()


@dataclass
class CollectLog:
    """What happened per task: seeds kept and seeds whose demo failed."""
    kept: dict[str, list[int]] = field(default_factory=dict)
    failed: dict[str, list[int]] = field(default_factory=dict)
    steps: int = 0


def record_demo(env, policy, seed: int, action_noise: float, rng: np.random.Generator,
                extra_steps: int = EXTRA_STEPS) -> tuple[Episode, bool]:
    """Run the expert once from `reset(seed)`; return the episode and whether it succeeded.

    With action noise the env executes the noisy action but the clean expert action is recorded
    (DART-style: the demos then show how to recover from small deviations).
    """
    obs = env.reset(seed=seed)
    images = {c: [] for c in env.cameras}
    states, actions = [], []
    success_at = None
    for t in range(env.max_steps):
        action = np.clip(policy.get_action(obs["raw"]), -1.0, 1.0).astype(np.float32)
        for c in env.cameras:
            images[c].append(obs["images"][c])
        states.append(obs["state"])
        actions.append(action)
        executed = action
        if action_noise > 0:
            executed = np.clip(action + rng.normal(0.0, action_noise, action.shape), -1.0, 1.0)
        obs, _, _, info = env.step(executed)
        if info["success"] and success_at is None:
            success_at = t
        if success_at is not None and t - success_at >= extra_steps:
            break
    episode = Episode(actions=np.stack(actions), states=np.stack(states),
                      images={c: np.stack(v) for c, v in images.items()},
                      task=env.task, success=success_at is not None,
                      action_names=ACTION_NAMES, state_names=STATE_NAMES,
                      source=f"metaworld:{env.task}:seed={seed}")
    return episode, success_at is not None


def expert_episodes(tasks: Sequence[str], episodes: int, seed: int = 0, image_size: int = 128,
                    camera: str | Sequence[str] = "corner2", action_noise: float = 0.0, max_steps: int = 500,
                    record: CollectLog | None = None, on_demo=None) -> Iterator[Episode]:
    """Yield `episodes` successful demos per task, on seeds seed, seed+1, ... (failures skipped).

    Raises ArpctlError when a task's expert fails too often (see max_attempts).
    """
    from arpctl.envs.metaworld import MetaWorldEnv

    record = record if record is not None else CollectLog()
    for task in tasks:
        policy = expert_policy(task)
        rng = np.random.default_rng(seed)
        kept = record.kept.setdefault(task, [])
        failed = record.failed.setdefault(task, [])
        with MetaWorldEnv(task, seed=seed, camera=camera, image_size=image_size,
                          max_steps=max_steps) as env:
            s = seed
            while len(kept) < episodes:
                if len(kept) + len(failed) >= max_attempts(episodes):
                    raise ArpctlError(
                        f"{task}: the scripted expert succeeded on only {len(kept)} of "
                        f"{len(kept) + len(failed)} seeds from {seed} (needed {episodes})")
                episode, ok = record_demo(env, policy, s, action_noise, rng)
                record.steps += episode.length
                (kept if ok else failed).append(s)
                if on_demo:
                    on_demo(task, s, ok)
                if ok:
                    yield episode
                else:
                    log.debug("%s: seed %d failed, dropped", task, s)
                s += 1


def collect_metaworld(tasks: str | Sequence[str], episodes: int, out: str | os.PathLike,
                      seed: int = 0, image_size: int = 128, camera: str | Sequence[str] = "corner2",
                      action_noise: float = 0.0, force: bool = False, progress: bool = True,
                      max_steps: int = 500) -> dict:
    """Collect scripted demos of each task into one LeRobotDataset v3.0 folder at `out`.

    `camera`: one Meta-World camera or several (each a video of the dataset).
    Returns the writer's summary plus failed (per task), seconds and demos_per_s.
    """
    from arpctl.data.lerobot import write_dataset
    from arpctl.util.outpath import DATASET, guard_output
    from arpctl.util.progress import Progress

    tasks = [tasks] if isinstance(tasks, str) else list(dict.fromkeys(tasks))
    if not tasks:
        raise UsageError("no Meta-World task given")
    for task in tasks:
        expert_policy(task)  # a bad name fails here, before anything is written
    cameras = [camera] if isinstance(camera, str) else list(camera)
    if not cameras:
        raise UsageError("no Meta-World camera given")
    check_at_least("--episodes", episodes, 1)
    guard_output(out, DATASET, force)

    record = CollectLog()
    start = time.monotonic()
    with Progress(len(tasks) * episodes, "collect", unit="demo", enabled=progress) as bar:
        def on_demo(task: str, s: int, ok: bool) -> None:
            bar.set(task=task, failed=sum(map(len, record.failed.values())))
            bar.update(1 if ok else 0)

        demos = expert_episodes(tasks, episodes, seed=seed, image_size=image_size, camera=cameras,
                                action_noise=action_noise, max_steps=max_steps, record=record,
                                on_demo=on_demo)
        # seeds/failed_seeds are filled in while the writer consumes `demos`, before it
        # writes the provenance file at the end.
        provenance = {
            "source": "metaworld",
            "tasks": tasks,
            "camera": cameras[0],  # what a one-camera dataset recorded before `cameras`
            "cameras": cameras,
            "image_size": image_size,
            "action_noise": action_noise,
            "max_steps": max_steps,
            "extra_steps_after_success": EXTRA_STEPS,
            "seeds": record.kept,
            "failed_seeds": record.failed,
            "experts": {t: type(expert_policy(t)).__name__ for t in tasks},
            "metaworld_version": _metaworld_version(),
            SETTLED_RESET: True,
        }
        fps = round(1.0 / _control_dt(tasks[0]), 6)
        summary = write_dataset(demos, out, fps=fps, robot_type=ROBOT_TYPE,
                                provenance=provenance, force=force)
    seconds = time.monotonic() - start
    return {
        **summary,
        "failed": {t: len(v) for t, v in record.failed.items()},
        "env_steps": record.steps,
        "seconds": round(seconds, 3),
        "demos_per_s": round(summary["episodes"] / seconds, 3) if seconds > 0 else None,
    }


def _control_dt(task: str) -> float:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[task]()
    try:
        return float(env.dt)
    finally:
        env.close()


def _metaworld_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("metaworld")
    except PackageNotFoundError:
        return "unknown"


def has_stale_first_frames(dataset: str | os.PathLike) -> bool:
    """A dataset arpctl collected on Meta-World before MetaWorldEnv.reset settled the layout: the first
    frame of each episode after the first shows the previous episode's drawer, goal, window..."""
    from arpctl.data.lerobot import PROVENANCE_PATH

    try:
        doc = read_json(Path(dataset) / PROVENANCE_PATH)
    except ArpctlError:
        return False  # not collected by arpctl (or unreadable: the reader says so)
    return isinstance(doc, dict) and doc.get("source") == "metaworld" and not doc.get(SETTLED_RESET)
