"""Action chunks + observation history from a LeRobotDataset v3.0 folder, as numpy batches.

Low-dimensional columns are loaded into memory; each camera's video is decoded once into a
uint8 memmap cache, so `batch()` is only fancy indexing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from arpctl.data.checks import check_info, read_stats
from arpctl.data.episode import ACTION, IMAGE_PREFIX, STATE
from arpctl.data.lerobot import DEFAULT_FEATURES
from arpctl.data.video import decode_video
from arpctl.util.errors import DataError

log = logging.getLogger("arpctl")

CACHE_DIRNAME = ".arpctl_cache"
LEROBOT_COLUMNS = tuple(DEFAULT_FEATURES)  # the per-frame columns every dataset has
REQUIRED_INFO = ("codebase_version", "fps", "features", "total_episodes", "total_frames",
                 "data_path")


def load_info(root: str | os.PathLike) -> dict:
    """meta/info.json of a v3.0 dataset, checked; DataError naming what is missing."""
    root = Path(root)
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise DataError(f"{root}: not a LeRobotDataset v3.0 folder (meta/info.json missing)")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(info, dict):
        raise DataError(f"{path}: expected a JSON object")
    for key in REQUIRED_INFO:
        if key not in info:
            raise DataError(f"{path}: field '{key}' missing")
    check_info(info, path)
    if info["codebase_version"] != "v3.0":
        raise DataError(f"{path}: codebase_version is {info['codebase_version']!r}, expected 'v3.0'")
    return info


def read_tasks(root: str | os.PathLike) -> list[str]:
    """The task strings of a dataset, by task index (meta/tasks.parquet)."""
    path = Path(root) / "meta" / "tasks.parquet"
    table = _read_parquet(path, ["task_index"])
    # pandas writes the index (the task string) as a column named "task" or "__index_level_0__"
    name = "task" if "task" in table.column_names else "__index_level_0__"
    if name not in table.column_names:
        raise DataError(f"{path}: column 'task' missing")
    by_index = dict(zip(table.column("task_index").to_pylist(), table.column(name).to_pylist()))
    if sorted(by_index) != list(range(len(by_index))):
        raise DataError(f"{path}: task_index is not 0..{len(by_index) - 1}")
    return [by_index[i] for i in range(len(by_index))]


def _read_parquet(path: Path, columns: list[str] | None = None, columns_only: list[str] | None = None):
    """The table at `path`, checked to hold `columns`; `columns_only` reads just those (big image columns stay on disk)."""
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DataError(f"{path}: missing")
    try:
        if columns_only:
            names = pq.read_schema(path).names
            missing = [c for c in columns_only if c not in names]
            if missing:
                raise DataError(f"{path}: column '{missing[0]}' missing")
        table = pq.read_table(path, columns=columns_only)
    except DataError:
        raise
    except Exception as err:  # noqa: BLE001 - pyarrow raises several types for a bad file
        raise DataError(f"{path}: not a readable parquet file ({err})") from None
    for column in columns or []:
        if column not in table.column_names:
            raise DataError(f"{path}: column '{column}' missing")
    return table


def vector_dim(features: dict, key: str, where: Path) -> int:
    shape = features[key]["shape"]
    if len(shape) != 1 or not isinstance(shape[0], int) or shape[0] < 0:
        raise DataError(f"{where}: feature '{key}' has shape {shape}, expected [dim]")
    return int(shape[0])


def _image_hw(feature: dict, key: str, where: Path) -> tuple[int, int]:
    """(height, width) of a camera feature; its names say the axis order ([h, w, c] or [c, h, w])."""
    shape, names = feature["shape"], feature.get("names") or ["height", "width", "channels"]
    if len(shape) != 3 or not all(isinstance(v, int) and v > 0 for v in shape) or len(names) != 3:
        raise DataError(f"{where}: feature '{key}' has shape {shape}, expected [height, width, 3]")
    axes = dict(zip(names, shape))
    h, w, c = (axes.get("height"), axes.get("width"), axes.get("channels", axes.get("channel")))
    if h is None or w is None:
        h, w, c = shape
    if c != 3:
        raise DataError(f"{where}: feature '{key}' has {c} channels, expected RGB (3)")
    return int(h), int(w)


def _image_of(cell, root: Path, where: str, shape: tuple[int, ...]) -> np.ndarray:
    """One image-feature cell ({"bytes": PNG/JPEG, "path": ...}, as lerobot stores them) -> RGB uint8."""
    import cv2

    data = cell.get("bytes") if isinstance(cell, dict) else None
    if not data and isinstance(cell, dict) and cell.get("path"):
        file = Path(cell["path"]) if Path(cell["path"]).is_absolute() else root / cell["path"]
        try:
            data = file.read_bytes()
        except OSError:
            raise DataError(f"{where}: image file {file} missing") from None
    if not data:
        raise DataError(f"{where}: no image bytes")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{where}: not a decodable image")
    if image.shape != tuple(shape):
        raise DataError(f"{where}: image is {image.shape}, info.json says {tuple(shape)}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _vectors(table, column: str, dim: int, path: Path) -> np.ndarray:
    import pyarrow as pa

    col = table.column(column).combine_chunks()
    if not pa.types.is_list(col.type) and not pa.types.is_fixed_size_list(col.type):
        raise DataError(f"{path}: column '{column}' is {col.type}, expected a list of floats")
    values = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float32)
    if values.size != len(col) * dim:
        raise DataError(f"{path}: column '{column}' rows are not all of length {dim}")
    return values.reshape(len(col), dim)


class ChunkDataset:
    """`ChunkDataset(root, horizon, history=1, cache_dir=None)`; see docs/ARCHITECTURE.md."""

    def __init__(self, root: str | os.PathLike, horizon: int, history: int = 1,
                 cache_dir: str | os.PathLike | None = None):
        if horizon < 1 or history < 1:
            raise DataError(f"horizon ({horizon}) and history ({history}) must be >= 1")
        self.root = Path(root)
        self.horizon, self.history = int(horizon), int(history)
        self.info = info = load_info(self.root)
        self._read_features(info["features"])
        self.fps = float(info["fps"])  # a number > 0 (load_info checked it)

        self._load_frames()
        self._load_episodes()
        self.tasks = self._load_tasks()
        self.stats = read_stats(self.root, {ACTION: self.action_dim, STATE: self.state_dim})
        cache = self._cache_folder(cache_dir) if self.cameras else None
        self._images = {camera: self._frame_cache(key, camera, cache / f"{camera}.u8")
                        for key, camera in zip(self.camera_keys, self.cameras)}

    # -- loading -------------------------------------------------------------------------------
    def _read_features(self, features: dict) -> None:
        """Which features arpctl uses: action, observation.state (optional), cameras (video or image)."""
        where = self.root / "meta/info.json"  # each feature has a shape and a dtype: load_info checked
        if ACTION not in features:
            raise DataError(f"{where}: no '{ACTION}' feature (the dataset has: {', '.join(features)}); "
                            f"arpctl learns actions")
        self.action_dim = vector_dim(features, ACTION, where)
        self.state_dim = vector_dim(features, STATE, where) if STATE in features else 0
        if STATE not in features:
            log.info("%s: no '%s' feature: the policy sees images only", self.root, STATE)
        self.video_keys = [k for k, f in features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in features.items() if f.get("dtype") == "image"]
        self.camera_keys = [k for k in features if k in self.video_keys or k in self.image_keys]
        self.cameras = [k[len(IMAGE_PREFIX):] if k.startswith(IMAGE_PREFIX) else k for k in self.camera_keys]
        self.image_shapes = {camera: _image_hw(features[key], key, where)
                             for key, camera in zip(self.camera_keys, self.cameras)}
        # one (h, w) where the cameras share it; else the first camera's (see image_shapes)
        self.image_shape = next(iter(self.image_shapes.values()), (0, 0))
        used = {ACTION, STATE, *self.camera_keys, *LEROBOT_COLUMNS}
        unused = [k for k in features if k not in used]
        if unused:
            log.info("%s: ignoring feature(s) arpctl does not use: %s", self.root, ", ".join(unused))

    def _load_frames(self) -> None:
        paths = sorted((self.root / "data").glob("*/*.parquet"))
        if not paths:
            raise DataError(f"{self.root}: no data/chunk-*/file-*.parquet files")
        needed = [ACTION, "episode_index", "index", "task_index"] + ([STATE] if self.state_dim else [])
        actions, states, episode, index, task = [], [], [], [], []
        self._data_paths = paths
        for path in paths:
            table = _read_parquet(path, needed, columns_only=needed)
            actions.append(_vectors(table, ACTION, self.action_dim, path))
            states.append(_vectors(table, STATE, self.state_dim, path) if self.state_dim
                          else np.zeros((table.num_rows, 0), np.float32))
            episode.append(table.column("episode_index").to_numpy().astype(np.int64))
            index.append(table.column("index").to_numpy().astype(np.int64))
            task.append(table.column("task_index").to_numpy().astype(np.int64))
        index = np.concatenate(index)
        order = np.argsort(index, kind="stable")
        if not np.array_equal(index[order], np.arange(len(index))):
            raise DataError(f"{self.root / 'data'}: column 'index' is not 0..{len(index) - 1}")
        self.actions = np.concatenate(actions)[order]
        self.states = np.concatenate(states)[order]
        self.episode_index_of_sample = np.concatenate(episode)[order]
        self.task_index_of_sample = np.concatenate(task)[order]
        if not (np.isfinite(self.actions).all() and np.isfinite(self.states).all()):
            raise DataError(f"{self.root / 'data'}: action or observation.state has NaN/inf")

    def _load_episodes(self) -> None:
        paths = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not paths:
            raise DataError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet files")
        needed = ["episode_index", "dataset_from_index", "dataset_to_index"]
        for key in self.video_keys:
            needed += [f"videos/{key}/chunk_index", f"videos/{key}/file_index",
                       f"videos/{key}/from_timestamp"]
        rows: list[dict] = []
        for path in paths:
            table = _read_parquet(path, needed)
            rows += table.select(needed).to_pylist()
        rows.sort(key=lambda r: r["episode_index"])
        if [r["episode_index"] for r in rows] != list(range(len(rows))):
            raise DataError(f"{paths[0]}: episode_index is not 0..{len(rows) - 1}")
        self.episode_rows = rows
        self.num_episodes = len(rows)
        self.episode_from = np.array([r["dataset_from_index"] for r in rows], dtype=np.int64)
        self.episode_to = np.array([r["dataset_to_index"] for r in rows], dtype=np.int64)
        n = len(self.actions)
        expected = np.repeat(np.arange(self.num_episodes), self.episode_to - self.episode_from)
        if self.episode_to[-1] != n or not np.array_equal(expected, self.episode_index_of_sample):
            raise DataError(f"{paths[0]}: dataset_from/to_index do not match the data files' "
                            f"episode_index column ({n} frames)")

    def _load_tasks(self) -> list[str]:
        return read_tasks(self.root)

    # -- video cache ---------------------------------------------------------------------------
    def _cache_key(self) -> str:
        h = hashlib.sha256((self.root / "meta" / "info.json").read_bytes())
        for path in sorted(self.root.glob("meta/episodes/*/*.parquet")) + \
                sorted(self.root.glob("data/*/*.parquet")) + sorted(self.root.glob("videos/**/*.mp4")):
            st = path.stat()
            h.update(f"{path.relative_to(self.root)}:{st.st_size}:{st.st_mtime_ns}".encode())
        return h.hexdigest()[:16]

    def _cache_folder(self, cache_dir) -> Path:
        candidates = [Path(cache_dir)] if cache_dir else [
            self.root / CACHE_DIRNAME, Path.home() / ".cache" / "arpctl"]
        key = self._cache_key()
        for base in candidates:
            folder = base / key
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError:
                continue
            if os.access(folder, os.W_OK):
                return folder
        raise DataError(f"{candidates[-1]}: cannot create a video cache folder there")

    def _frame_cache(self, key: str, camera: str, path: Path) -> np.ndarray:
        """The camera's frames as a read-only (frames, h, w, 3) memmap, decoding on first use."""
        shape = (len(self.actions), *self.image_shapes[camera], 3)
        if path.is_file() and path.stat().st_size == int(np.prod(shape)):
            return np.memmap(path, dtype=np.uint8, mode="r", shape=shape)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        cache = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=shape)
        try:
            if key in self.video_keys:
                self._decode_camera(key, cache)
            else:
                self._decode_images(key, cache)
            cache.flush()
            del cache
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return np.memmap(path, dtype=np.uint8, mode="r", shape=shape)

    def _decode_images(self, key: str, cache: np.ndarray) -> None:
        """An image feature: PNG/JPEG bytes (or a file path) per row of the data files."""
        row = 0
        for path in self._data_paths:
            table = _read_parquet(path, [key, "index"], columns_only=[key, "index"])
            index = table.column("index").to_numpy().astype(np.int64)
            for i, cell in zip(index, table.column(key).to_pylist()):
                cache[i] = _image_of(cell, self.root, f"{path}: {key} at index {i}", cache.shape[1:])
                row += 1
        if row != len(cache):
            raise DataError(f"{self.root / 'data'}: {key} has {row} images for {len(cache)} frames")

    def _decode_camera(self, key: str, cache: np.ndarray) -> None:
        """Decode each of `key`'s video files once, putting frames at their dataset rows."""
        files: dict[tuple[int, int], list[dict]] = {}
        for row in self.episode_rows:
            files.setdefault((row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"]),
                             []).append(row)
        filled = np.zeros(len(cache), dtype=bool)
        for (chunk, file), rows in files.items():
            path = self.root / self.info.get("video_path", "").format(
                video_key=key, chunk_index=chunk, file_index=file)
            starts = np.array([r[f"videos/{key}/from_timestamp"] for r in rows])
            order = np.argsort(starts)
            starts = starts[order]
            rows = [rows[i] for i in order]

            def place(t: float, rgb: np.ndarray) -> None:
                i = max(int(np.searchsorted(starts, t + 0.5 / self.fps, side="right")) - 1, 0)
                row = rows[i]
                offset = int(round((t - starts[i]) * self.fps))
                length = row["dataset_to_index"] - row["dataset_from_index"]
                if 0 <= offset < length:
                    if rgb.shape != cache.shape[1:]:
                        raise DataError(f"{path}: frames are {rgb.shape}, info.json says "
                                        f"{cache.shape[1:]}")
                    cache[row["dataset_from_index"] + offset] = rgb
                    filled[row["dataset_from_index"] + offset] = True

            decode_video(path, self.fps, place)
        if not filled.all():
            first = int(np.argmin(filled))
            raise DataError(f"{self.root / 'videos' / key}: no video frame for dataset row {first} "
                            f"(episode {self.episode_index_of_sample[first]})")

    # -- sampling ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.actions)

    def sample_ids(self, episodes: list[int]) -> np.ndarray:
        """The sample ids (frame rows) of those episodes, in order."""
        bad = [e for e in episodes if not 0 <= e < self.num_episodes]
        if bad:
            raise DataError(f"{self.root}: episodes {bad} out of range 0..{self.num_episodes - 1}")
        if not len(episodes):
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([np.arange(self.episode_from[e], self.episode_to[e])
                               for e in episodes]).astype(np.int64)

    def batch(self, sample_ids: np.ndarray) -> dict:
        ids = np.asarray(sample_ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= len(self)):
            raise DataError(f"{self.root}: sample ids must be in 0..{len(self) - 1}")
        episode = self.episode_index_of_sample[ids]
        start, end = self.episode_from[episode], self.episode_to[episode]
        future = ids[:, None] + np.arange(self.horizon)[None, :]
        action_is_pad = future >= end[:, None]
        future = np.minimum(future, end[:, None] - 1)
        past = ids[:, None] + np.arange(-self.history + 1, 1)[None, :]
        past = np.maximum(past, start[:, None])
        return {
            "actions": self.actions[future],
            "action_is_pad": action_is_pad,
            "states": self.states[past],
            "images": {camera: np.asarray(self._images[camera][past]) for camera in self.cameras},
            "task_index": self.task_index_of_sample[ids],
            "episode_index": episode,
        }
