"""Write episodes as a LeRobotDataset v3.0 folder (the layout lerobot 0.4.x reads).

Episodes go, in order, into data parquet files and one mp4 per camera, each file taking episodes
until it reaches the layout's `*_size_in_mb` (then the next file starts, as lerobot does); each
episode's rows are `dataset_from_index..dataset_to_index` and its video span, within its file,
`from_timestamp..to_timestamp`. Episodes (or their parts) are consumed one at a time: only the
low-dimensional columns are kept in memory.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from arpctl import __version__
from arpctl.data.episode import ACTION, IMAGE_PREFIX, STATE, Episode
from arpctl.data.stats import ImageStats, to_json, vector_stats
from arpctl.data.video import VideoWriter
from arpctl.util.errors import DataError
from arpctl.util.fsutil import atomic_dir, atomic_write_json
from arpctl.util.outpath import DATASET

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
PROVENANCE_PATH = DATASET.marker  # its presence is what lets --force replace a dataset

# The per-frame columns LeRobot adds to every dataset.
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def write_dataset(episodes: Iterable[Episode], out: str | os.PathLike, *, fps: float,
                  robot_type: str, provenance: dict, force: bool = False,
                  data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
                  video_files_size_in_mb: float = VIDEO_FILES_SIZE_IN_MB) -> dict:
    """Stream `episodes` into a v3.0 dataset at `out`; nothing appears at `out` unless complete.

    Episodes may come in parts (`Episode.continued`). As lerobot does, a data or video file takes
    episodes until it reaches its `*_size_in_mb`; the next episode starts the next file (an
    episode never spans two files).
    Returns a summary: out, episodes, frames, tasks, cameras, fps, bytes, files.
    Raises DataError naming the episode and field on NaN/inf or inconsistent shapes.
    """
    out = Path(out)
    with atomic_dir(out, force=force, kind=DATASET) as tmp:
        writer = _Writer(tmp, fps, robot_type, data_files_size_in_mb, video_files_size_in_mb)
        try:
            for episode in episodes:
                writer.add(episode)
            summary = writer.finish(provenance)
        except BaseException:
            writer.abort()
            raise
    return {"out": str(out), **summary}


def _names(names: list[str] | None, dim: int, prefix: str) -> list[str]:
    return list(names) if names and len(names) == dim else [f"{prefix}_{i}" for i in range(dim)]


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    """The (chunk, file) after this one: CHUNKS_SIZE files per chunk folder, as lerobot numbers them."""
    return (chunk + 1, 0) if file + 1 >= CHUNKS_SIZE else (chunk, file + 1)


def _arrow_columns(columns: dict[str, np.ndarray]) -> dict:
    import pyarrow as pa

    arrays = {}
    for key, values in columns.items():
        if values.ndim == 2 and values.shape[1] == 0:  # e.g. a recording with no proprioception
            arrays[key] = pa.array([[]] * len(values), type=pa.list_(pa.float32()))
        elif values.ndim == 2:
            flat = pa.array(values.astype(np.float32).reshape(-1))
            arrays[key] = pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
        else:
            arrays[key] = pa.array(values)
    return arrays


class _OpenEpisode:
    """An episode whose parts are still coming: its low-dim parts and per-camera image stats."""

    def __init__(self, index: int, ep: Episode, label: str, cameras: list[str]):
        self.index, self.task, self.label, self.source = index, ep.task, label, ep.source
        self.actions: list[np.ndarray] = []
        self.states: list[np.ndarray] = []
        self.image_stats = {key: ImageStats() for key in cameras}
        self.row: dict = {}
        self.length = 0


class _Writer:
    def __init__(self, root: Path, fps: float, robot_type: str, data_mb: float, video_mb: float):
        if not (data_mb > 0 and video_mb > 0):
            raise DataError(f"file size limits must be positive, got data {data_mb} MB, video {video_mb} MB")
        self.root, self.fps, self.robot_type = root, float(fps), robot_type
        self.data_mb, self.video_mb = float(data_mb), float(video_mb)
        self.videos: dict[str, VideoWriter] = {}
        self.video_file: dict[str, tuple[int, int]] = {}
        self.video_info: dict[str, dict] = {}
        self.image_stats: dict[str, ImageStats] = {}
        self.features: dict[str, dict] | None = None
        self.tasks: dict[str, int] = {}
        self.columns: dict[str, list[np.ndarray]] = {k: [] for k in
                                                     (ACTION, STATE, *DEFAULT_FEATURES)}
        self.episode_rows: list[dict] = []
        self.frames = 0
        self.sources: list[str] = []
        self.data_writer = None
        self.data_sink = None   # the data file, opened here: abort() closes it even when the writer cannot
        self.data_path: Path | None = None
        self.data_file = (0, 0)
        self.data_bytes = 0
        self.open: _OpenEpisode | None = None
        self.videos_closed = False

    # -- per episode ---------------------------------------------------------------------------
    def add(self, ep: Episode) -> None:
        if self.open is None:
            index = len(self.episode_rows)
            label = f"episode {index}" + (f" ({ep.source})" if ep.source else "")
            self._check(ep, label)
            if self.features is None:
                self._start(ep)
            self._begin(index, ep, label)
        else:
            self._check(ep, self.open.label)
            if ep.task != self.open.task:
                raise DataError(f"{self.open.label}: a part has task {ep.task!r}, the episode {self.open.task!r}")
        current = self.open
        for camera, frames in ep.images.items():
            key = IMAGE_PREFIX + camera
            self.videos[key].write(frames)
            current.image_stats[key].update(frames)
        current.actions.append(ep.actions)
        current.states.append(ep.states)
        current.length += ep.length
        if not ep.continued:
            self._end()

    def _begin(self, index: int, ep: Episode, label: str) -> None:
        """Open the episode; start new data/video files first where the current ones are full."""
        if self.data_bytes >= self.data_mb * 1e6:
            self._close_data_file()
            self.data_file = _next_file(*self.data_file)
        row = {}
        for key, video in self.videos.items():
            if video.frames and video.size_bytes() >= self.video_mb * 1e6:
                self.video_info[key] = video.close()
                self.video_file[key] = _next_file(*self.video_file[key])
                self.videos[key] = self._video(key, video.width, video.height)
            chunk, file = self.video_file[key]
            row[f"videos/{key}/chunk_index"] = chunk
            row[f"videos/{key}/file_index"] = file
            row[f"videos/{key}/from_timestamp"] = self.videos[key].frames / self.fps
        self.open = _OpenEpisode(index, ep, label, list(self.videos))
        self.open.row = row

    def _end(self) -> None:
        import pyarrow as pa

        ep, self.open = self.open, None
        T = ep.length
        if T == 0:
            raise DataError(f"{ep.label}: has no frames")
        task_index = self.tasks.setdefault(ep.task, len(self.tasks))
        frame_index = np.arange(T, dtype=np.int64)
        cols = {
            ACTION: np.concatenate(ep.actions),
            STATE: np.concatenate(ep.states),
            "timestamp": (frame_index / self.fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(T, ep.index, dtype=np.int64),
            "index": self.frames + frame_index,
            "task_index": np.full(T, task_index, dtype=np.int64),
        }
        row = {"episode_index": ep.index, "tasks": [ep.task], "length": T,
               "data/chunk_index": self.data_file[0], "data/file_index": self.data_file[1],
               "dataset_from_index": self.frames, "dataset_to_index": self.frames + T, **ep.row}
        for key in self.videos:
            row[f"videos/{key}/to_timestamp"] = self.videos[key].frames / self.fps
            self.image_stats[key].merge(ep.image_stats[key])
            row.update(_flat_stats(key, ep.image_stats[key].result()))
        for key, values in cols.items():
            self.columns[key].append(values)
            row.update(_flat_stats(key, vector_stats(values)))
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        table = pa.table(_arrow_columns(cols))
        if self.data_writer is None:
            import pyarrow.parquet as pq

            path = self.root / DATA_PATH.format(chunk_index=self.data_file[0], file_index=self.data_file[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            self.data_path = path
            with naming_the_file(path):
                self.data_sink = pa.OSFile(str(path), "wb")
                self.data_writer = pq.ParquetWriter(self.data_sink, table.schema, compression="snappy")
        with naming_the_file(self.data_path):
            self.data_writer.write_table(table)   # one row group per episode
        self.data_bytes += table.nbytes
        self.episode_rows.append(row)
        self.frames += T
        if ep.source:
            self.sources.append(ep.source)

    def _close_data_file(self) -> None:
        if self.data_writer is not None:
            with naming_the_file(self.data_path):
                self.data_writer.close()
            self.data_sink.close()
            self.data_writer = self.data_sink = None
        self.data_bytes = 0

    def _check(self, ep: Episode, label: str) -> None:
        T = ep.length
        if T == 0 and self.open is None:
            raise DataError(f"{label}: has no frames")
        if ep.states.shape[0] != T:
            raise DataError(f"{label}: observation.state has {ep.states.shape[0]} frames, "
                            f"action has {T}")
        for field, values in ((ACTION, ep.actions), (STATE, ep.states)):
            bad = ~np.isfinite(values)
            if bad.any():
                frame = int(np.argwhere(bad)[0][0])
                raise DataError(f"{label}: {field} has NaN/inf (first at frame {frame})")
        for camera, frames in ep.images.items():
            if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
                raise DataError(f"{label}: {IMAGE_PREFIX}{camera} must be (T, h, w, 3) uint8, "
                                f"got {frames.dtype} {frames.shape}")
            if frames.shape[0] != T:
                raise DataError(f"{label}: {IMAGE_PREFIX}{camera} has {frames.shape[0]} frames, "
                                f"action has {T}")
        if self.features is None:
            return
        expected = {ACTION: self.features[ACTION]["shape"][0], STATE: self.features[STATE]["shape"][0]}
        for field, values in ((ACTION, ep.actions), (STATE, ep.states)):
            if values.shape[1] != expected[field]:
                raise DataError(f"{label}: {field} has dim {values.shape[1]}, "
                                f"earlier episodes have {expected[field]}")
        cameras = sorted(IMAGE_PREFIX + c for c in ep.images)
        if cameras != sorted(self.videos):
            raise DataError(f"{label}: cameras {cameras} differ from earlier episodes' "
                            f"{sorted(self.videos)}")
        for camera, frames in ep.images.items():
            shape = list(frames.shape[1:])
            if shape != self.features[IMAGE_PREFIX + camera]["shape"]:
                raise DataError(f"{label}: {IMAGE_PREFIX}{camera} frames are {shape}, earlier "
                                f"episodes' {self.features[IMAGE_PREFIX + camera]['shape']}")

    def _video(self, key: str, width: int, height: int) -> VideoWriter:
        chunk, file = self.video_file[key]
        path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
        return VideoWriter(path, self.fps, width=width, height=height)

    def _start(self, ep: Episode) -> None:
        self.features = {
            ACTION: {"dtype": "float32", "shape": [ep.actions.shape[1]],
                     "names": _names(ep.action_names, ep.actions.shape[1], "action")},
            STATE: {"dtype": "float32", "shape": [ep.states.shape[1]],
                    "names": _names(ep.state_names, ep.states.shape[1], "state")},
        }
        for camera, frames in ep.images.items():
            key = IMAGE_PREFIX + camera
            h, w = frames.shape[1:3]
            self.features[key] = {"dtype": "video", "shape": [h, w, 3],
                                  "names": ["height", "width", "channels"], "info": None}
            self.video_file[key] = (0, 0)
            self.videos[key] = self._video(key, w, h)
            self.image_stats[key] = ImageStats()
        self.features.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})

    # -- at the end ----------------------------------------------------------------------------
    def finish(self, provenance: dict) -> dict:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self.open is not None:
            raise DataError(f"{self.open.label}: its last part never came (the source stopped mid-episode)")
        if not self.episode_rows:
            raise DataError("no episodes to write")
        self._close_data_file()
        for key, video in self.videos.items():
            self.video_info[key] = video.close()
            self.features[key]["info"] = self.video_info[key]
        self.videos_closed = True

        data = {k: np.concatenate(v) for k, v in self.columns.items()}
        episodes_path = self.root / EPISODES_PATH
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        with naming_the_file(episodes_path):
            pq.write_table(pa.Table.from_pylist(self.episode_rows), episodes_path)
        _write_tasks(self.root / TASKS_PATH, list(self.tasks))

        stats = {key: vector_stats(values) for key, values in data.items()}
        stats.update({key: s.result() for key, s in self.image_stats.items()})
        atomic_write_json(self.root / "meta/stats.json", to_json(stats))

        n = len(self.episode_rows)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": n,
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": _mb(self.data_mb),
            "video_files_size_in_mb": _mb(self.video_mb),
            "fps": int(self.fps) if self.fps.is_integer() else self.fps,
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.videos else None,
            "features": self.features,
        }
        atomic_write_json(self.root / "meta/info.json", info)
        atomic_write_json(self.root / PROVENANCE_PATH, {
            **provenance,
            "sources": sorted(set(self.sources)),
            "arpctl_version": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        })
        size = sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())
        return {
            "episodes": n,
            "frames": self.frames,
            "tasks": list(self.tasks),
            "cameras": [k[len(IMAGE_PREFIX):] for k in self.videos],
            "fps": info["fps"],
            "bytes": size,
            "files": {"data": self.data_file[0] * CHUNKS_SIZE + self.data_file[1] + 1,
                      "video": {k[len(IMAGE_PREFIX):]: c * CHUNKS_SIZE + f + 1
                                for k, (c, f) in self.video_file.items()}},
        }

    def abort(self) -> None:
        # already failing, and the folder is removed anyway: close what can be closed. A writer whose
        # last flush fails (a full disk) leaves the file open, which would keep the disk busy
        for closable in (self.data_writer, self.data_sink):
            if closable is not None:
                try:
                    closable.close()
                except Exception:  # noqa: BLE001
                    pass
        self.data_writer = self.data_sink = None
        if not self.videos_closed:
            for video in self.videos.values():
                video.abort()


@contextlib.contextmanager
def naming_the_file(path: Path):
    """pyarrow's write errors (a full disk) name no file: the error the user sees names it."""
    try:
        yield
    except OSError as err:
        if err.filename:
            raise
        raise OSError(err.errno, str(err), str(path)) from err


def _mb(value: float) -> int | float:
    return int(value) if float(value).is_integer() else value


def _flat_stats(key: str, stats: dict[str, np.ndarray]) -> dict:
    return {f"stats/{key}/{name}": np.asarray(v).tolist() for name, v in stats.items()}


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes it: task strings as the index, a task_index column.

    The pandas metadata makes `pd.read_parquet` (what lerobot calls) restore the index.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "task": pa.array(tasks, pa.string())})
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    with naming_the_file(path):
        pq.write_table(table, path)
