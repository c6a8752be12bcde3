"""LIBERO demonstrations (robomimic-layout HDF5, one file per task) -> Episodes.

State is the 7 arm joint angles + the 2 gripper finger positions (9-d): what the robot itself
measures, unlike ee_states, which LIBERO derives from the simulator. Actions are the 7-d
OSC commands (delta position 3, delta axis-angle 3, gripper 1).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from arpctl.data.episode import Episode
from arpctl.util.errors import DataError

FPS = 20
ROBOT_TYPE = "panda"
CAMERAS = {"agentview_rgb": "image", "eye_in_hand_rgb": "wrist_image"}
STATE_KEYS = ("joint_states", "gripper_states")
STATE_NAMES = [f"joint_{i}" for i in range(7)] + ["gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
_SCENE_PREFIX = re.compile(r"^(?:[A-Z0-9]+_)*SCENE\d+_")


def instruction_from_filename(path: str | Path) -> str:
    """KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5 -> "turn on the stove"."""
    name = Path(path).name
    name = name[: -len("_demo.hdf5")] if name.endswith("_demo.hdf5") else Path(name).stem
    return _SCENE_PREFIX.sub("", name).replace("_", " ").strip()


def _normalise(text: str) -> str:
    return " ".join(text.lower().strip().rstrip(".").split())


def count_demos(paths: Iterable[str | Path]) -> int:
    """How many episodes `read_libero` will yield (for a progress bar); opens each file once."""
    import h5py

    total = 0
    for path in paths:
        with _open(Path(path), h5py) as f:
            total += len(_demo_names(Path(path), f))
    return total


def read_libero(paths: Iterable[str | Path]) -> Iterator[Episode]:
    """One Episode per demo, file after file, one demo in memory at a time."""
    import h5py

    for path in map(Path, paths):
        with _open(path, h5py) as f:
            demos = _demo_names(path, f)
            task = _task(path, f)
            for demo in demos:
                try:
                    episode = _episode(path, f, demo, task)
                except OSError as err:  # a truncated file fails when a missing block is read
                    raise DataError(f"{path}: data/{demo}: unreadable ({err})") from None
                yield episode


def _open(path: Path, h5py) -> Any:
    if not path.is_file():
        raise DataError(f"{path}: not found")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DataError(f"{path}: not a readable HDF5 file (truncated or corrupt? {err})") from None


def _demo_names(path: Path, f) -> list[str]:
    data = f.get("data")
    if data is None or not hasattr(data, "keys"):
        raise DataError(f"{path}: data: missing (not a LIBERO/robomimic file: expected a 'data' group)")
    demos = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
    if not demos:
        raise DataError(f"{path}: data: no demo_<i> groups")
    return sorted(demos, key=lambda k: int(k.split("_")[1]))


def _task(path: Path, f) -> str:
    raw = f["data"].attrs.get("problem_info")
    if raw is None:
        raise DataError(f"{path}: data.attrs[problem_info]: missing (not a LIBERO file)")
    try:
        info = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
        task = str(info["language_instruction"]).strip()
    except (json.JSONDecodeError, KeyError, TypeError):
        raise DataError(f"{path}: data.attrs[problem_info]: expected JSON with a "
                        f"language_instruction") from None
    expected = instruction_from_filename(path)
    if _normalise(task) != _normalise(expected):
        raise DataError(f"{path}: problem_info language_instruction {task!r} does not match the "
                        f"file name's {expected!r}")
    return task


def _read(path: Path, group, key: str, field: str) -> np.ndarray:
    if key not in group:
        raise DataError(f"{path}: {field}: missing")
    return group[key][()]


def _check_finite(path: Path, field: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        step = int(np.argwhere(bad)[0][0])
        kind = "NaN" if np.isnan(values[step]).any() else "inf"
        raise DataError(f"{path}: {field}: contains {kind} at step {step}")


def _episode(path: Path, f, demo: str, task: str) -> Episode:
    group = f["data"][demo]
    base = f"data/{demo}"
    actions = _read(path, group, "actions", f"{base}/actions").astype(np.float64)
    steps = len(actions)
    if actions.ndim != 2 or actions.shape[1] != 7 or steps == 0:
        raise DataError(f"{path}: {base}/actions: expected shape (T, 7), got {actions.shape}")
    _check_finite(path, f"{base}/actions", actions)
    if "obs" not in group:
        raise DataError(f"{path}: {base}/obs: missing")
    obs = group["obs"]
    parts = []
    for key, width in zip(STATE_KEYS, (7, 2)):
        value = _read(path, obs, key, f"{base}/obs/{key}").astype(np.float64)
        if value.shape != (steps, width):
            raise DataError(f"{path}: {base}/obs/{key}: expected shape ({steps}, {width}), got {value.shape}")
        _check_finite(path, f"{base}/obs/{key}", value)
        parts.append(value)
    images = {}
    for key, camera in CAMERAS.items():
        frames = _read(path, obs, key, f"{base}/obs/{key}")
        if frames.ndim != 4 or frames.shape[0] != steps or frames.shape[3] != 3 or frames.dtype != np.uint8:
            raise DataError(f"{path}: {base}/obs/{key}: expected ({steps}, H, W, 3) uint8, "
                            f"got {frames.shape} {frames.dtype}")
        # LIBERO renders upside down (OpenGL's origin); turn 180 degrees upright, as LeRobot does.
        images[camera] = np.ascontiguousarray(frames[:, ::-1, ::-1])
    return Episode(actions=actions, states=np.hstack(parts), images=images, task=task,
                   action_names=list(ACTION_NAMES), state_names=list(STATE_NAMES),
                   source=f"{path}:{demo}")
