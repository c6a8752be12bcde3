"""How well can any policy do on reach-v3 that sees the goal only through one camera? As JSON.

reach-v3's goal is a small sphere drawn anew in a 20 x 10 x 25 cm box at every reset; success is the
hand within 5 cm of it. The goal is not in the proprio state, so a policy knows it only from the
image, and one camera gives its direction, not its depth. This measures the ceiling that sets:

- `blind`: always reaching for one point (the goals' mean): a policy that ignores the image;
- `exact_image_position`: knowing the goal's exact image position (sub-pixel, no noise) and reaching
  for the mean of the goals seen at that position (k nearest of many layouts);
- `pixel_position`: the same, knowing only which pixel of `--image-size` the goal's centre falls in;
- `ten_demos_linear`: the same exact image position, but the map from it to the goal learnt by least
  squares from 10 layouts (a demo set's worth), averaged over many draws of 10;
- `ten_demos_nearest`: reaching for the goal of the nearest of 10 demos (known exactly): a policy
  that recognises which demo a layout is closest to and replays it, interpolating nothing.

Goals come from the environment's own resets (its sampling and rejection rule). The projection is
checked against the renderer: the goal site's pixel centroid against where the camera model puts
it (`reprojection_error_px`).

  python benchmarks/reach_ceiling.py [--image-size 64] [--layouts 10000] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from arpctl.envs.metaworld import MetaWorldEnv  # noqa: E402

TASK = "reach-v3"
SUCCESS_RADIUS = 0.05  # reach-v3: success is reach_dist <= 0.05


def camera_model(env: MetaWorldEnv, camera: str, size: int):
    """points (N, 3) -> (N, 2) (row, col) pixel positions in the frames MetaWorldEnv returns."""
    import mujoco

    model, data = env._env.model, env._env.data
    mujoco.mj_forward(model, data)
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    position, rotation = data.cam_xpos[cid].copy(), data.cam_xmat[cid].reshape(3, 3).copy()
    focal = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)

    def project(points: np.ndarray) -> np.ndarray:
        local = (points - position) @ rotation  # camera frame: x right, y up, looking along -z
        u, v = focal * local[:, 0] / -local[:, 2], focal * local[:, 1] / -local[:, 2]
        # The renderer returns the GL buffer bottom-up and mirrored left-right (see _Renderer.render).
        return np.stack([(size - 1) / 2 + v, (size - 1) / 2 - u], axis=1)

    return project


def goal_pixels(env: MetaWorldEnv, camera: str) -> np.ndarray:
    """(row, col) centroid of the pixels the goal site changes in the current frame."""
    site = env._env.model.site("goal")
    rgba = site.rgba.copy()
    shown = env.render()[camera].astype(int)
    site.rgba[3] = 0.0
    hidden = env.render()[camera].astype(int)
    site.rgba[:] = rgba
    changed = np.argwhere(np.abs(shown - hidden).sum(-1) > 0)
    return changed.mean(0) if len(changed) else np.full(2, np.nan)


def sample_layouts(env: MetaWorldEnv, layouts: int, seed: int) -> np.ndarray:
    env._env.seed(seed)
    goals = np.empty((layouts, 3))
    for i in range(layouts):
        env._env.reset()
        goals[i] = env._env._target_pos
    return goals


def success(estimates: np.ndarray, goals: np.ndarray) -> float:
    return float((np.linalg.norm(estimates - goals, axis=1) <= SUCCESS_RADIUS).mean())


def nearest_mean(train_uv, train_goals, test_uv, k: int) -> np.ndarray:
    out = np.empty((len(test_uv), 3))
    for start in range(0, len(test_uv), 512):
        d = ((test_uv[start:start + 512, None] - train_uv[None]) ** 2).sum(-1)
        nearest = np.argpartition(d, k, axis=1)[:, :k]
        out[start:start + 512] = train_goals[nearest].mean(1)
    return out


def ten_demo_linear(train_uv, train_goals, test_uv, test_goals, draws: int, rng) -> float:
    rates = []
    design = np.column_stack([test_uv, np.ones(len(test_uv))])
    for _ in range(draws):
        pick = rng.choice(len(train_uv), 10, replace=False)
        a = np.column_stack([train_uv[pick], np.ones(10)])
        coef, *_ = np.linalg.lstsq(a, train_goals[pick], rcond=None)
        rates.append(success(design @ coef, test_goals))
    return float(np.mean(rates))


def ten_demo_nearest(train_goals, test_goals, draws: int, rng) -> float:
    rates = []
    for _ in range(draws):
        demos = train_goals[rng.choice(len(train_goals), 10, replace=False)]
        nearest = np.linalg.norm(test_goals[:, None] - demos[None], axis=-1).argmin(1)
        rates.append(success(demos[nearest], test_goals))
    return float(np.mean(rates))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--camera", default="corner2")
    parser.add_argument("--layouts", type=int, default=10000, help="resets sampled (half to fit, half to test)")
    parser.add_argument("--neighbours", type=int, default=50)
    parser.add_argument("--quick", action="store_true", help="1,000 layouts: a smoke run")
    args = parser.parse_args()
    if args.quick:
        args.layouts = 1000

    env = MetaWorldEnv(TASK, camera=args.camera, image_size=args.image_size)
    try:
        project = camera_model(env, args.camera, args.image_size)
        errors = []
        for seed in range(5):
            env.reset(seed=seed)
            errors.append(np.linalg.norm(goal_pixels(env, args.camera) - project(env._env._target_pos[None])[0]))
        goals = sample_layouts(env, args.layouts, seed=12345)
    finally:
        env.close()

    uv = project(goals)
    half = len(goals) // 2
    train_uv, train_goals, test_uv, test_goals = uv[:half], goals[:half], uv[half:], goals[half:]
    rng = np.random.default_rng(0)
    report = {
        "task": TASK, "camera": args.camera, "image_size": args.image_size, "layouts": len(goals),
        "reprojection_error_px": round(float(np.mean(errors)), 2),
        "goal_box_extent_px": np.round(np.ptp(uv, axis=0), 1).tolist(),
        "success_blind": round(success(np.broadcast_to(train_goals.mean(0), test_goals.shape), test_goals), 3),
        "success_exact_image_position": round(success(nearest_mean(train_uv, train_goals, test_uv, args.neighbours),
                                                      test_goals), 3),
        "success_pixel_position": round(success(nearest_mean(np.round(train_uv), train_goals, np.round(test_uv),
                                                             args.neighbours), test_goals), 3),
        "success_ten_demos_linear": round(ten_demo_linear(train_uv, train_goals, test_uv, test_goals, 200, rng), 3),
        "success_ten_demos_nearest": round(ten_demo_nearest(train_goals, test_goals, 200, rng), 3),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
