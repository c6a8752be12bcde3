"""Meta-World (metaworld 3.x) single-task environment with fast headless rendering.

Each env owns its MuJoCo GL context and makes it current before every render: with EGL, a
second env in one process otherwise renders into the wrong (or a freed) context and returns
black frames without any error.
"""

from __future__ import annotations

import atexit
import difflib
import functools
import logging
import os
import weakref
from typing import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from arpctl.util.errors import ArpctlError, UsageError  # noqa: E402

# PyOpenGL logs "No OpenGL_accelerate module loaded" at INFO, which the CLI would show.
logging.getLogger("OpenGL").setLevel(logging.WARNING)

# QueST / LeRobot move corner2 closer to the table.
CORNER2_POS = (0.75, 0.075, 0.7)
MAX_STEPS = 500

# Renderers still open at exit are closed while EGL is intact (GLContext.__del__ fails later).
_OPEN_RENDERERS: "weakref.WeakSet[_Renderer]" = weakref.WeakSet()


def _close_open_renderers() -> None:
    for renderer in list(_OPEN_RENDERERS):
        renderer.close()


def task_names() -> list[str]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return list(ALL_V3_ENVIRONMENTS)


def is_metaworld_task(name: str) -> bool:
    return name in task_names()


def check_task(task: str) -> str:
    names = task_names()
    if task not in names:
        close = difflib.get_close_matches(task, names, n=3) or names[:4]
        raise UsageError(f"unknown Meta-World task {task!r}: expected a v3 task such as "
                         f"{', '.join(close)} ({len(names)} in all)")
    return task


class _Renderer:
    """Offscreen RGB rendering of fixed cameras; shadows, reflections and MSAA off (~10x faster)."""

    def __init__(self, model, size: int, cameras: Sequence[str]):
        import mujoco
        from mujoco import gl_context

        self._mj = mujoco
        self.model, self.size = model, size
        self.camera_ids = {}
        for name in cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                valid = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i)
                         for i in range(model.ncam)]
                raise UsageError(f"unknown Meta-World camera {name!r}: expected one of "
                                 f"{', '.join(valid)}")
            self.camera_ids[name] = cid
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self.gl = gl_context.GLContext(size, size)
        self.gl.make_current()
        self.context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.context)
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.rect = mujoco.MjrRect(0, 0, size, size)
        if not _OPEN_RENDERERS:
            # Registered after mujoco's GL module (atexit runs last-in first): ours runs first.
            atexit.unregister(_close_open_renderers)
            atexit.register(_close_open_renderers)
        _OPEN_RENDERERS.add(self)

    def render(self, data, camera: str) -> np.ndarray:
        mj = self._mj
        self.gl.make_current()
        self.camera.fixedcamid = self.camera_ids[camera]
        mj.mjv_updateScene(self.model, data, self.option, None, self.camera,
                           mj.mjtCatBit.mjCAT_ALL, self.scene)
        mj.mjr_render(self.rect, self.scene, self.context)
        pixels = np.empty((self.size, self.size, 3), dtype=np.uint8)
        mj.mjr_readPixels(pixels, None, self.rect, self.context)
        # readPixels is bottom-up, and Meta-World's cameras are mounted rolled by 180 degrees:
        # the upright image is the buffer mirrored left-right (= the usual frame rotated 180).
        return np.ascontiguousarray(pixels[:, ::-1])

    def close(self) -> None:
        if self.gl is None:
            return
        # Free GL objects while our own context is current, then the context itself.
        self.gl.make_current()
        self.context.free()
        self.gl.free()
        self.gl = None
        _OPEN_RENDERERS.discard(self)


class MetaWorldEnv:
    """`MetaWorldEnv(task, seed=0, camera="corner2", image_size=128, max_steps=500)`.

    `reset(seed=None) -> obs`; `step(action, render=True) -> (obs, reward, done, info)`,
    `info["success"]` (actions are clipped to [-1, 1]);
    obs = {"images": {camera: (size, size, 3) uint8}, "state": (8,) float32, "raw": (39,)}.
    Object and goal positions are drawn anew at every reset from the env's seeded RNG;
    `reset(seed=s)` gives the same layout for the same s.
    """

    def __init__(self, task: str, seed: int = 0, camera: str | Sequence[str] = "corner2",
                 image_size: int = 128, max_steps: int = MAX_STEPS):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.task = check_task(task)
        self.cameras = [camera] if isinstance(camera, str) else list(camera)
        self.image_size, self.max_steps = int(image_size), int(max_steps)
        if self.image_size < 8 or self.max_steps < 1:
            raise UsageError(f"image_size ({image_size}) must be >= 8 and max_steps "
                             f"({max_steps}) >= 1")
        env = ALL_V3_ENVIRONMENTS[task]()
        # What the goal-observable MT1 setup does, but with a fresh layout at every reset.
        env._partially_observable = False
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.__dict__.pop("sawyer_observation_space", None)  # cached for the old observability
        env._set_task_called = True
        env.max_path_length = self.max_steps
        self._env = env
        model = env.model
        if "corner2" in self.cameras:
            import mujoco

            model.cam_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")] = CORNER2_POS
        self._renderer = _Renderer(model, self.image_size, self.cameras)
        self.fps = 1.0 / env.dt
        self.action_dim = 4
        self.state_dim = 8
        self._seed = int(seed)
        self._steps = 0
        self._seeded = False

    def _obs(self, raw: np.ndarray, render: bool = True) -> dict:
        state = np.concatenate([raw[0:4], raw[18:22]]).astype(np.float32)
        images = self.render() if render else {}
        return {"images": images, "state": state, "raw": raw.astype(np.float64)}

    def render(self) -> dict[str, np.ndarray]:
        return {c: self._renderer.render(self._env.data, c) for c in self.cameras}

    def reset(self, seed: int | None = None) -> dict:
        if seed is not None or not self._seeded:
            self._env.seed(self._seed if seed is None else int(seed))
            self._seeded = True
        self._env.reset()
        # Meta-World's reset_model moves bodies and sites in the model (a drawer, a window, reach's
        # goal marker) after its last mj_forward: without one, the first frame (and the objects'
        # part of the first raw obs) still shows the previous layout on 30 of the 50 tasks.
        import mujoco

        mujoco.mj_forward(self._env.model, self._env.data)
        raw = self._env._get_obs()
        raw[18:36] = raw[:18]  # as Meta-World's own reset: the "previous frame" is this one
        self._steps = 0
        obs = self._obs(raw)
        for camera, image in obs["images"].items():
            # A scene always has lit pixels: all-black means a broken GL context, not a dark room.
            if not image.any():
                raise ArpctlError(f"{self.task}: camera {camera} rendered an all-black frame "
                                  f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}); the GL context is broken")
        return obs

    def step(self, action, render: bool = True) -> tuple[dict, float, bool, dict]:
        """`render=False` skips the (dominant) rendering cost: obs["images"] is then {}."""
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(-1), -1.0, 1.0)
        if action.shape != (4,):
            raise UsageError(f"Meta-World action must have 4 values, got {action.shape[0]}")
        if self._steps >= self.max_steps:
            raise UsageError(f"{self.task}: step() after the episode ended; call reset()")
        raw, reward, _, _, info = self._env.step(action)
        self._steps += 1
        success = bool(info.get("success", 0.0) >= 1.0)
        done = success or self._steps >= self.max_steps
        out = {**info, "success": success, "steps": self._steps}
        return self._obs(raw, render), float(reward), done, out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def __enter__(self) -> "MetaWorldEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def metaworld_env_factory(meta, max_steps: int = MAX_STEPS):
    """`task -> MetaWorldEnv` rendering what a dataset recorded (DatasetMeta): its cameras, its image size.

    Meta-World renders every camera at one square size; a dataset whose cameras differ (or are not
    square) cannot be rendered as recorded, and is refused before any episode. The factory is a
    partial of a module-level function, so it pickles into `--eval-workers` processes.
    """
    shapes = {camera: tuple(meta.image_shapes[camera]) for camera in meta.cameras}
    if len(set(shapes.values())) > 1 or any(h != w for h, w in shapes.values()):
        sizes = ", ".join(f"{c} {h}x{w}" for c, (h, w) in shapes.items())
        raise UsageError(f"Meta-World renders every camera at one square size; the run's cameras are {sizes}")
    size = next(iter(shapes.values()))[0]
    return functools.partial(_make_env, cameras=list(meta.cameras), image_size=size, max_steps=max_steps)


def _make_env(task: str, cameras: list[str], image_size: int, max_steps: int) -> MetaWorldEnv:
    return MetaWorldEnv(task, camera=cameras, image_size=image_size, max_steps=max_steps)
