"""Meta-World simulation and rendering speed, scripted-demo throughput and expert success, as JSON.

- env.step only (random actions); step + 128x128 render with arpctl's renderer (no shadows, reflections, MSAA)
  versus metaworld's default renderer (gymnasium's MujocoRenderer, same camera and size);
- demos/s of `collect_metaworld` (render + H.264 encode + dataset files);
- the scripted experts' success rate on fresh seeds (no rendering).

  python benchmarks/metaworld_speed.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

TASK = "pick-place-v3"
EXPERT_TASKS = ["reach-v3", "drawer-open-v3", "button-press-topdown-v3"]


def random_actions(steps: int) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (steps, 4)).astype(np.float32)


def step_rate(env, steps: int, render: bool) -> float:
    """steps/s of env.step alone (random actions, no policy), resetting every 500 steps."""
    env.reset(seed=0)
    start = time.perf_counter()
    for action in random_actions(steps):
        _, _, done, _ = env.step(action, render=render)
        if done:
            env.reset()
    return steps / (time.perf_counter() - start)


def default_renderer_rate(steps: int, size: int) -> float:
    """Metaworld's own rendering path: env.render() through gymnasium's MujocoRenderer."""
    import mujoco
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from arpctl.envs.metaworld import CORNER2_POS

    env = ALL_V3_ENVIRONMENTS[TASK](render_mode="rgb_array", camera_name="corner2",
                                    width=size, height=size)
    env._partially_observable = False
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.__dict__.pop("sawyer_observation_space", None)
    env._set_task_called = True
    env.model.cam_pos[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")] = CORNER2_POS
    env.seed(0)
    env.reset()
    env.render()  # the renderer's first call creates its GL context
    start = time.perf_counter()
    for action in random_actions(steps):
        _, _, _, truncated, _ = env.step(action)
        env.render()
        if truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def expert_success(task: str, episodes: int, seed: int = 1000) -> float:
    from arpctl.envs.metaworld import MetaWorldEnv
    from arpctl.sources.metaworld import expert_policy

    policy = expert_policy(task)
    successes = 0
    with MetaWorldEnv(task, image_size=16) as env:
        for i in range(episodes):
            obs, done, info = env.reset(seed=seed + i), False, {"success": False}
            while not done:
                obs, _, done, info = env.step(policy.get_action(obs["raw"]), render=False)
            successes += info["success"]
    return successes / episodes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few seconds: fewer steps, demos, episodes")
    args = parser.parse_args(argv)
    steps = 200 if args.quick else 2000
    render_steps = 100 if args.quick else 500
    demos = 2 if args.quick else 10
    episodes = 3 if args.quick else 20

    from arpctl.envs.metaworld import MetaWorldEnv
    from arpctl.sources.metaworld import collect_metaworld

    with MetaWorldEnv(TASK, image_size=128) as env:
        step_only = step_rate(env, steps, render=False)
        fast = step_rate(env, render_steps, render=True)
    default = default_renderer_rate(render_steps // 4, 128)

    with tempfile.TemporaryDirectory() as tmp:
        summary = collect_metaworld(TASK, demos, os.path.join(tmp, "ds"), image_size=128,
                                    progress=False)
    result = {
        "task": TASK,
        "image_size": 128,
        "env_step_per_s": round(step_only, 1),
        "step_render_fast_per_s": round(fast, 1),
        "step_render_default_per_s": round(default, 1),
        "fast_render_speedup": round(fast / default, 2),
        "demos": demos,
        "demos_seconds": summary["seconds"],
        "demos_per_s": summary["demos_per_s"],
        "demo_frames": summary["frames"],
        "expert_success": {t: expert_success(t, episodes) for t in EXPERT_TASKS},
        "expert_episodes": episodes,
        "quick": args.quick,
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
