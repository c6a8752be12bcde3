"""Conversion recipes: which ROS 2 topics become which dataset features (TOML, see datasets/*.toml)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from arpctl.util.errors import DataError

TIME_BASES = ("log", "header")
ON_STALE = ("drop", "end")
ON_CORRUPT = ("stop", "skip")
JOINT_FIELDS = ("position", "velocity", "effort")
DEFAULT_RESIZE = (128, 128)


@dataclass(frozen=True)
class CameraSpec:
    name: str
    topic: str
    resize: tuple[int, int]            # (height, width) of the stored frames
    max_age: float | None = None       # seconds; None: the recipe's max_age


@dataclass(frozen=True)
class StateSpec:
    topic: str
    fields: tuple[str, ...] = ("position",)
    joints: tuple[str, ...] | None = None   # None: sorted by name
    max_age: float | None = None


@dataclass(frozen=True)
class ActionSpec:
    topic: str
    field: str = "position"                 # for sensor_msgs/JointState actions
    joints: tuple[str, ...] | None = None   # for JointState actions; None: sorted by name
    names: tuple[str, ...] | None = None    # for array actions; None: action_0, action_1, ...
    max_age: float | None = None


@dataclass(frozen=True)
class Recipe:
    fps: float
    task: str
    cameras: dict[str, CameraSpec]
    state: StateSpec
    action: ActionSpec
    time_base: str = "log"
    max_age: float | None = None            # None: 2 / fps
    on_stale: str = "drop"
    on_corrupt: str = "stop"                # a corrupt chunk or image: stop there, or skip its frames
    split_gap: float | None = None          # seconds of silence that start a new episode
    robot_type: str = "unknown"
    source: str = "<recipe>"                # the file it came from, for messages
    text: str = ""                          # the TOML text, for provenance

    def age_limit(self, spec: CameraSpec | StateSpec | ActionSpec) -> float:
        if spec.max_age is not None:
            return spec.max_age
        return self.max_age if self.max_age is not None else 2.0 / self.fps

    @property
    def topics(self) -> list[str]:
        """Every required topic, cameras first."""
        return [c.topic for c in self.cameras.values()] + [self.state.topic, self.action.topic]


def load_recipe(path: str | Path) -> Recipe:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f"{path}: cannot read recipe ({err.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise DataError(f"{path}: not valid TOML ({err})") from None
    return parse_recipe(data, source=str(path), text=text)


class _Table:
    """Typed access to one TOML table that remembers which keys were used, to reject the rest."""

    def __init__(self, data: Any, source: str, prefix: str):
        if not isinstance(data, dict):
            raise DataError(f"{source}: {prefix or 'recipe'}: expected a table")
        self.data, self.source, self.prefix = data, source, prefix

    def _where(self, key: str) -> str:
        return f"{self.source}: {self.prefix + '.' if self.prefix else ''}{key}"

    def check_keys(self, allowed: set[str]) -> None:
        for key in self.data:
            if key not in allowed:
                raise DataError(f"{self._where(key)}: unknown key (expected one of: "
                                f"{', '.join(sorted(allowed))})")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ..., choices=None) -> Any:
        if key not in self.data:
            if default is ...:
                raise DataError(f"{self._where(key)}: missing (required)")
            return default
        value = self.data[key]
        # bool is an int in Python; a number field must not accept `true`.
        if not isinstance(value, kind) or (isinstance(value, bool) and bool not in _as_tuple(kind)):
            raise DataError(f"{self._where(key)}: expected {_kind_name(kind)}, got {value!r}")
        if choices is not None and value not in choices:
            raise DataError(f"{self._where(key)}: expected one of {', '.join(map(repr, choices))}, "
                            f"got {value!r}")
        return value

    def positive(self, key: str, default: Any = ...) -> float | None:
        value = self.get(key, (int, float), default)
        if value is not None and not (math.isfinite(value) and value > 0):  # TOML has nan and inf
            raise DataError(f"{self._where(key)}: expected a positive finite number, got {value!r}")
        return None if value is None else float(value)

    def strings(self, key: str, default: Any = ..., choices=None) -> tuple[str, ...] | None:
        value = self.get(key, list, default)
        if value is None:
            return None
        if not value or not all(isinstance(v, str) and v for v in value):
            raise DataError(f"{self._where(key)}: expected a non-empty list of strings, got {value!r}")
        if len(set(value)) != len(value):
            raise DataError(f"{self._where(key)}: has duplicates: {value!r}")
        for v in value:
            if choices is not None and v not in choices:
                raise DataError(f"{self._where(key)}: {v!r} is not one of {', '.join(choices)}")
        return tuple(value)

    def table(self, key: str) -> "_Table":
        if key not in self.data:
            raise DataError(f"{self._where(key)}: missing (required table [{key}])")
        return _Table(self.data[key], self.source, f"{self.prefix + '.' if self.prefix else ''}{key}")


def _as_tuple(kind) -> tuple:
    return kind if isinstance(kind, tuple) else (kind,)


def _kind_name(kind) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a table"}
    return " or ".join(names.get(k, k.__name__) for k in _as_tuple(kind))


def parse_recipe(data: dict, source: str = "<recipe>", text: str = "") -> Recipe:
    root = _Table(data, source, "")
    root.check_keys({"fps", "task", "time_base", "max_age", "on_stale", "on_corrupt", "split_gap", "robot_type",
                     "cameras", "state", "action"})
    cameras_table = root.table("cameras")
    if not cameras_table.data:
        raise DataError(f"{source}: cameras: expected at least one [cameras.<name>] table")
    cameras = {name: _camera(name, cameras_table.table(name)) for name in cameras_table.data}
    state, action = _state(root.table("state")), _action(root.table("action"))
    for cam in cameras.values():  # a camera topic carries images, never joints or actions
        for role, topic in (("state", state.topic), ("action", action.topic)):
            if cam.topic == topic:
                raise DataError(f"{source}: cameras.{cam.name}.topic: {topic!r} is also the {role} topic; "
                                f"a camera needs an image topic of its own")
    return Recipe(
        fps=root.positive("fps"),
        task=root.get("task", str),
        cameras=cameras,
        state=state,
        action=action,
        time_base=root.get("time_base", str, "log", choices=TIME_BASES),
        max_age=root.positive("max_age", None),
        on_stale=root.get("on_stale", str, "drop", choices=ON_STALE),
        on_corrupt=root.get("on_corrupt", str, "stop", choices=ON_CORRUPT),
        split_gap=root.positive("split_gap", None),
        robot_type=root.get("robot_type", str, "unknown"),
        source=source,
        text=text,
    )


def _camera(name: str, t: _Table) -> CameraSpec:
    t.check_keys({"topic", "resize", "max_age"})
    resize = t.get("resize", list, list(DEFAULT_RESIZE))
    if len(resize) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                   for v in resize):
        raise DataError(f"{t._where('resize')}: expected [height, width] as two positive integers, "
                        f"got {resize!r}")
    if resize[0] % 2 or resize[1] % 2:  # fail now, not after reading the bags: yuv420p video
        raise DataError(f"{t._where('resize')}: expected even numbers (the video is yuv420p), got {resize!r}")
    return CameraSpec(name=name, topic=t.get("topic", str), resize=(resize[0], resize[1]),
                      max_age=t.positive("max_age", None))


def _state(t: _Table) -> StateSpec:
    t.check_keys({"topic", "fields", "joints", "max_age"})
    return StateSpec(topic=t.get("topic", str),
                     fields=t.strings("fields", ["position"], choices=JOINT_FIELDS),
                     joints=t.strings("joints", None),
                     max_age=t.positive("max_age", None))


def _action(t: _Table) -> ActionSpec:
    t.check_keys({"topic", "field", "joints", "names", "max_age"})
    return ActionSpec(topic=t.get("topic", str),
                      field=t.get("field", str, "position", choices=JOINT_FIELDS),
                      joints=t.strings("joints", None),
                      names=t.strings("names", None),
                      max_age=t.positive("max_age", None))
