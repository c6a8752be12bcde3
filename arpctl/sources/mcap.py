"""ROS 2 bags (rosbag2 folders or bare .mcap files) -> Episodes on a fixed fps grid, per a Recipe.

Two passes over each bag: the first reads every timestamp and the small messages (joints,
actions) and plans the ticks; the second decodes only the camera frames that the ticks pick,
straight into the episode's arrays, and yields each episode as soon as its frames are in.
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from arpctl.data.episode import Episode
from arpctl.util.errors import DataError
from arpctl.sources.recipe import ActionSpec, CameraSpec, Recipe

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
ARRAYS = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
CAMERA_TYPES = (IMAGE, COMPRESSED_IMAGE)
ACTION_TYPES = (*ARRAYS, JOINT_STATE)
RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")
DECODE_THREADS = min(4, os.cpu_count() or 1)
IN_FLIGHT = 64  # frames decoding at once: bounds the memory of messages held for the threads


def find_bags(paths: Iterable[str | Path]) -> list[Path]:
    """Each path is a rosbag2 folder, a bare .mcap, or a folder holding such bags (one episode each)."""
    bags: list[Path] = []
    for path in map(Path, paths):
        if path.is_file():
            if path.suffix != ".mcap":
                raise DataError(f"{path}: expected a .mcap file or a rosbag2 folder")
            bags.append(path)
        elif (path / "metadata.yaml").is_file():
            bags.append(path)
        elif path.is_dir():
            inner = sorted(p for p in path.iterdir()
                           if (p.is_file() and p.suffix == ".mcap") or (p / "metadata.yaml").is_file())
            if not inner:
                raise DataError(f"{path}: not a rosbag2 folder (no metadata.yaml) and holds no bags")
            bags.extend(inner)
        else:
            raise DataError(f"{path}: not found")
    return bags


@dataclass
class SalvageReport:
    """What a non-seeking read recovered from a damaged bag. None: not knowable (no metadata)."""

    bag: str
    damaged: bool = False
    error: str = ""
    bytes_dropped: int = 0                  # bytes after the last readable chunk
    messages_recovered: int = 0
    messages_dropped: int | None = None     # from metadata.yaml, where the bag has one
    seconds_dropped: float | None = None

    def line(self) -> str:
        msgs = "an unknown number of" if self.messages_dropped is None else str(self.messages_dropped)
        secs = "unknown" if self.seconds_dropped is None else f"{self.seconds_dropped:.3f} s"
        return (f"{self.bag}: salvaged {self.messages_recovered} messages; dropped {self.bytes_dropped} "
                f"bytes, {msgs} messages, {secs} of recording ({self.error})")


# -- reading -------------------------------------------------------------------------------------

class _RosbagsStream:
    """The normal reader: rosbags AnyReader over the whole bag (needs an intact summary)."""

    def __init__(self, bag: Path):
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        self.reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        try:
            self.reader.open()
        except (AnyReaderError, OSError, ValueError) as err:
            raise _Unreadable(str(err) or type(err).__name__) from None
        self.topics = {c.topic: c.msgtype for c in self.reader.connections}
        self.counts = {c.topic: 0 for c in self.reader.connections}
        for c in self.reader.connections:
            self.counts[c.topic] += c.msgcount

    def scan(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        conns = [c for c in self.reader.connections if c.topic in topics]
        for conn, log_ns, raw in self.reader.messages(connections=conns):
            yield conn.topic, log_ns, (raw, conn.msgtype)

    def decode(self, payload: Any) -> Any:
        return self.reader.deserialize(*payload)

    def close(self) -> None:
        self.reader.close()


class _Unreadable(Exception):
    pass


class _SalvageStream:
    """Reads MCAP files front to back without their summary, stopping quietly at the damage."""

    def __init__(self, bag: Path):
        self.bag = bag
        self.meta = _bag_metadata(bag) if bag.is_dir() else None
        if bag.is_file():
            self.files = [bag]
        elif self.meta and self.meta.get("relative_file_paths"):
            self.files = [bag / p for p in self.meta["relative_file_paths"]]
        else:
            self.files = sorted(bag.glob("*.mcap"))
        self.topics: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self.report = SalvageReport(bag=str(bag))
        from mcap_ros2.decoder import DecoderFactory

        self._factory = DecoderFactory()
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def scan(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        from mcap.reader import NonSeekingReader

        report = SalvageReport(bag=str(self.bag))
        last_ns = None
        for path in self.files:
            size = path.stat().st_size
            with open(path, "rb") as f:
                good = 0
                try:
                    reader = NonSeekingReader(f)
                    for schema, channel, message in reader.iter_messages(log_time_order=False):
                        # Chunks are read whole before their messages come out: this is a chunk end.
                        good = f.tell()
                        report.messages_recovered += 1
                        last_ns = message.log_time if last_ns is None else max(last_ns, message.log_time)
                        if channel.topic not in self.topics:
                            self.topics[channel.topic] = schema.name if schema else "?"
                            self.counts[channel.topic] = 0
                        self.counts[channel.topic] += 1
                        if channel.topic in topics:
                            yield channel.topic, message.log_time, (channel, schema, message.data)
                    good = size
                except Exception as err:  # noqa: BLE001 - salvage means: keep what came before any failure
                    report.damaged = True
                    report.error = f"{path.name}: {type(err).__name__} {err}".strip()
                report.bytes_dropped += size - good
        if self.meta and report.damaged:
            total = self.meta.get("message_count")
            if isinstance(total, int):
                report.messages_dropped = max(total - report.messages_recovered, 0)
            try:
                end_ns = (self.meta["starting_time"]["nanoseconds_since_epoch"]
                          + self.meta["duration"]["nanoseconds"])
                if last_ns is not None:
                    report.seconds_dropped = max(end_ns - last_ns, 0) / 1e9
            except (KeyError, TypeError):
                pass
        self.report = report

    def decode(self, payload: Any) -> Any:
        channel, schema, data = payload
        decoder = self._decoders.get(channel.id)
        if decoder is None:
            from mcap.exceptions import McapError

            try:
                decoder = self._factory.decoder_for(channel.message_encoding, schema)
            except McapError as err:
                raise DataError(f"{self.bag}: {channel.topic}: cannot parse its schema ({err})") from None
            if decoder is None:
                raise DataError(f"{self.bag}: {channel.topic}: not a ROS 2 topic (cdr + ros2msg schema)")
            self._decoders[channel.id] = decoder
        return decoder(data)

    def close(self) -> None:
        pass


def _bag_metadata(bag: Path) -> dict | None:
    from ruamel.yaml import YAML

    try:
        data = YAML(typ="safe").load((bag / "metadata.yaml").read_text())
        return data["rosbag2_bagfile_information"]
    except Exception:  # noqa: BLE001 - a damaged bag may have damaged metadata too; then it is unknown
        return None


def _open(bag: Path, salvage: bool):
    try:
        return _RosbagsStream(bag)
    except _Unreadable as err:
        if not salvage:
            raise DataError(f"{bag}: cannot read the bag ({err}); if the recording was cut off, "
                            f"--salvage converts what precedes the damage") from None
    return _SalvageStream(bag)


# -- message contents ----------------------------------------------------------------------------

def _as_u8(data: Any) -> np.ndarray:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8)


def _stamp_ns(msg: Any) -> int | None:
    header = getattr(msg, "header", None)
    if header is None:
        return None
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _at(bag: Path, topic: str, t_ns: int) -> str:
    return f"{bag}: {topic} at t={t_ns / 1e9:.6f} s"


class _JointVector:
    """JointState -> one vector, joints in the recipe's order (or by name), fields concatenated."""

    def __init__(self, bag: Path, topic: str, fields: tuple[str, ...], joints: tuple[str, ...] | None):
        self.bag, self.topic, self.fields, self.joints = bag, topic, fields, joints
        self._perm: dict[tuple[str, ...], np.ndarray] = {}

    @property
    def names(self) -> list[str]:
        return [f"{j}.{f}" for f in self.fields for j in self.joints or ()]

    def __call__(self, msg: Any, t_ns: int) -> np.ndarray:
        names = tuple(msg.name)
        perm = self._perm.get(names)
        if perm is None:
            if self.joints is None:
                self.joints = tuple(sorted(names))
            index = {n: i for i, n in enumerate(names)}
            for joint in self.joints:
                if joint not in index:
                    raise DataError(f"{_at(self.bag, self.topic, t_ns)}: joint {joint!r} missing "
                                    f"(the message has: {', '.join(names) or 'no joints'})")
            perm = self._perm[names] = np.array([index[j] for j in self.joints], dtype=np.int64)
        parts = []
        for name in self.fields:
            values = np.asarray(getattr(msg, name), dtype=np.float64)
            if values.shape != (len(names),):
                raise DataError(f"{_at(self.bag, self.topic, t_ns)}: {name} has {values.size} values "
                                f"for {len(names)} joints")
            parts.append(values[perm])
        return np.concatenate(parts)


class _ArrayVector:
    """Float64/Float32MultiArray -> its data, of one fixed length."""

    def __init__(self, bag: Path, topic: str, names: tuple[str, ...] | None):
        self.bag, self.topic, self._names, self.dim = bag, topic, names, None

    @property
    def names(self) -> list[str]:
        return list(self._names) if self._names else [f"action_{i}" for i in range(self.dim or 0)]

    def __call__(self, msg: Any, t_ns: int) -> np.ndarray:
        values = np.asarray(msg.data, dtype=np.float64).ravel()
        if self.dim is None:
            self.dim = values.size
            if self._names and len(self._names) != self.dim:
                raise DataError(f"{_at(self.bag, self.topic, t_ns)}: {self.dim} values but the recipe "
                                f"names {len(self._names)}")
        if values.size != self.dim:
            raise DataError(f"{_at(self.bag, self.topic, t_ns)}: {values.size} values, "
                            f"expected {self.dim} as in the first message")
        return values


class _Frame:
    """An Image or CompressedImage message -> (height, width, 3) uint8 RGB at the recipe's size."""

    def __init__(self, bag: Path, spec: CameraSpec):
        self.bag, self.spec = bag, spec
        self._flag: int | None = None   # cv2 read flag; reduced-size JPEG decoding once known safe

    def __call__(self, msg: Any, t_ns: int) -> np.ndarray:
        import cv2

        if hasattr(msg, "format"):
            image = self._decode(cv2, msg, t_ns)
        else:
            image = self._raw(cv2, msg, t_ns)
        h, w = self.spec.resize
        if image.shape[:2] != (h, w):
            shrink = image.shape[0] >= h and image.shape[1] >= w
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return image

    def _decode(self, cv2, msg: Any, t_ns: int) -> np.ndarray:
        buf = _as_u8(msg.data)
        image = cv2.imdecode(buf, self._flag if self._flag is not None else cv2.IMREAD_COLOR)
        if image is None:  # cv2 signals corrupt data by None, not by raising
            raise DataError(f"{_at(self.bag, self.spec.topic, t_ns)}: corrupt {msg.format or 'compressed'} "
                            f"image (cv2.imdecode failed)")
        if self._flag is None:
            self._flag = self._reduced_flag(cv2, image.shape[:2], msg.format)
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def _reduced_flag(self, cv2, shape: tuple[int, int], fmt: str) -> int:
        # libjpeg decodes at 1/2, 1/4, 1/8 scale for much less work; use the smallest that still
        # covers the target size. PNG has no such shortcut.
        if "png" in fmt.lower():
            return cv2.IMREAD_COLOR
        h, w = self.spec.resize
        for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                             (2, cv2.IMREAD_REDUCED_COLOR_2)):
            if shape[0] // factor >= h and shape[1] // factor >= w:
                return flag
        return cv2.IMREAD_COLOR

    def _raw(self, cv2, msg: Any, t_ns: int) -> np.ndarray:
        if msg.encoding not in RAW_ENCODINGS:
            raise DataError(f"{_at(self.bag, self.spec.topic, t_ns)}: image encoding {msg.encoding!r} "
                            f"not supported (expected one of: {', '.join(RAW_ENCODINGS)})")
        channels = 1 if msg.encoding == "mono8" else 3
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = _as_u8(msg.data)
        if step < w * channels or data.size < h * step:
            raise DataError(f"{_at(self.bag, self.spec.topic, t_ns)}: image data holds {data.size} bytes, "
                            f"expected {h}x{step} for {w}x{h} {msg.encoding}")
        image = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
        if msg.encoding == "bgr8":
            return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        if msg.encoding == "mono8":
            return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        return np.ascontiguousarray(image)


# -- resampling ----------------------------------------------------------------------------------

@dataclass
class Resampled:
    ticks: np.ndarray                      # (T,) int64 ns, the kept ticks
    picks: dict[str, np.ndarray]           # stream -> (T,) index of the latest message at or before each tick
    stale: int = 0                         # ticks dropped for want of a fresh message
    discarded: int = 0                     # ticks after an on_stale="end" cut


def resample(times: dict[str, np.ndarray], fps: float, max_age: dict[str, float], on_stale: str,
             lo: int | None = None, hi: int | None = None) -> Resampled:
    """Ticks every 1/fps from the first instant every stream has a message (within [lo, hi]).

    `times[s]` is sorted int64 ns. For each tick and stream: the latest message at or before the
    tick (never one from the future), fresh if no older than `max_age[s]` seconds.
    """
    lo = min(int(t[0]) for t in times.values()) if lo is None else lo
    hi = max(int(t[-1]) for t in times.values()) if hi is None else hi
    firsts, lasts = [], []
    for t in times.values():
        inside = t[(t >= lo) & (t <= hi)]
        if inside.size == 0:
            return Resampled(np.zeros(0, np.int64), {s: np.zeros(0, np.int64) for s in times})
        firsts.append(int(inside[0]))
        lasts.append(int(inside[-1]))
    t0, t_end = max(firsts), min(lasts)
    count = int(np.floor((t_end - t0) * fps / 1e9 + 1e-9)) + 1 if t_end >= t0 else 0
    # Integer nanoseconds from the start, so the grid never drifts.
    ticks = t0 + np.round(np.arange(count) * (1e9 / fps)).astype(np.int64)
    picks, fresh = {}, np.ones(count, bool)
    for stream, t in times.items():
        idx = np.searchsorted(t, ticks, side="right") - 1
        fresh &= ticks - t[idx] <= int(round(max_age[stream] * 1e9))
        picks[stream] = idx
    if on_stale == "end":
        stale_at = np.flatnonzero(~fresh)
        cut = int(stale_at[0]) if stale_at.size else count
        keep, stale, discarded = np.arange(cut), 0, count - cut
    else:
        keep = np.flatnonzero(fresh)
        stale, discarded = count - keep.size, 0
    return Resampled(ticks[keep], {s: p[keep] for s, p in picks.items()}, stale, discarded)


def split_points(times: Iterable[np.ndarray], gap: float | None) -> list[tuple[int, int]]:
    """[lo, hi] ns spans separated by more than `gap` seconds with no message on any topic."""
    merged = np.sort(np.concatenate(list(times)))
    if gap is None or merged.size < 2:
        return [(int(merged[0]), int(merged[-1]))]
    cuts = np.flatnonzero(np.diff(merged) > gap * 1e9)
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts, [merged.size - 1]])
    return [(int(merged[a]), int(merged[b])) for a, b in zip(starts, ends)]


# -- the source ----------------------------------------------------------------------------------

@dataclass
class _Index:
    """Pass one's result for one stream: sorted times and, per sorted position, what it points at."""

    times: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)   # state/action vectors

    def sorted(self) -> tuple[np.ndarray, np.ndarray]:
        times = np.asarray(self.times, dtype=np.int64)
        order = np.argsort(times, kind="stable")
        return times[order], order


class McapSource:
    """Iterate Episodes out of bags; `stats` and `salvage_reports` fill in as bags are read."""

    def __init__(self, bags: list[Path], recipe: Recipe, salvage: bool = False):
        self.bags, self.recipe, self.salvage = bags, recipe, salvage
        self.stats: list[dict] = []
        self.salvage_reports: list[SalvageReport] = []
        self.on_salvage: Callable[[SalvageReport], None] | None = None

    def __iter__(self) -> Iterator[Episode]:
        for bag in self.bags:
            yield from self._bag(bag)

    def _bag(self, bag: Path) -> Iterator[Episode]:
        stream = _open(bag, self.salvage)
        try:
            if isinstance(stream, _RosbagsStream):
                self._check_topics(bag, stream.topics, stream.counts)
            index, state_vec, action_vec = self._index(bag, stream)
            if isinstance(stream, _SalvageStream):
                self.salvage_reports.append(stream.report)
                if self.on_salvage:
                    self.on_salvage(stream.report)
                if stream.report.messages_recovered == 0:
                    raise DataError(f"{bag}: nothing readable before the damage ({stream.report.error})")
                self._check_topics(bag, stream.topics, stream.counts)
            plans, stat = self._plan(bag, index)
            self.stats.append(stat)
            yield from self._episodes(bag, stream, index, plans, state_vec, action_vec)
        finally:
            stream.close()

    def _expected_types(self) -> dict[str, tuple[str, ...]]:
        r = self.recipe
        expected = {c.topic: CAMERA_TYPES for c in r.cameras.values()}
        expected[r.state.topic] = (JOINT_STATE,)
        # A topic both state and action must be a JointState.
        expected[r.action.topic] = expected.get(r.action.topic, ACTION_TYPES)
        return expected

    def _check_type(self, bag: Path, topic: str, msgtype: str) -> None:
        types = self._expected_types()[topic]
        if msgtype not in types:
            raise DataError(f"{bag}: topic {topic!r} is {msgtype}, expected {' or '.join(types)}")

    def _check_topics(self, bag: Path, topics: dict[str, str], counts: dict[str, int]) -> None:
        have = ", ".join(f"{t} ({topics[t]})" for t in sorted(topics)) or "no topics"
        for topic in self.recipe.topics:
            if topic not in topics or counts.get(topic, 0) == 0:
                why = "not found" if topic not in topics else "has no messages"
                raise DataError(f"{bag}: topic {topic!r} (from {self.recipe.source}) {why}; "
                                f"the bag has: {have}")
            self._check_type(bag, topic, topics[topic])

    def _index(self, bag: Path, stream) -> tuple[dict[str, _Index], _JointVector, Any]:
        """Pass one: every timestamp; the state and action vectors."""
        recipe = self.recipe
        state_vec = _JointVector(bag, recipe.state.topic, recipe.state.fields, recipe.state.joints)
        action_vec = None
        index = {name: _Index() for name in self._streams()}
        names_of: dict[str, list[str]] = {}
        for name, cam in recipe.cameras.items():
            names_of.setdefault(cam.topic, []).append(name)
        names_of.setdefault(recipe.state.topic, []).append("state")
        names_of.setdefault(recipe.action.topic, []).append("action")
        header_clock = recipe.time_base == "header"
        for topic, log_ns, payload in stream.scan(set(names_of)):
            names = names_of[topic]
            if not index[names[0]].times:  # first sight: a salvaged bag tells its types only now
                self._check_type(bag, topic, stream.topics[topic])
            if action_vec is None and "action" in names:
                action_vec = self._action_vector(bag, recipe.action, stream.topics[topic])
            needs_msg = header_clock or "state" in names or "action" in names
            msg = stream.decode(payload) if needs_msg else None
            stamp = _stamp_ns(msg) if header_clock else None
            t_ns = log_ns if stamp is None else stamp
            for name in names:
                entry = index[name]
                entry.times.append(t_ns)
                if name == "state":
                    entry.values.append(state_vec(msg, t_ns))
                elif name == "action":
                    entry.values.append(action_vec(msg, t_ns))
        return index, state_vec, action_vec

    @staticmethod
    def _action_vector(bag: Path, spec: ActionSpec, msgtype: str) -> _JointVector | _ArrayVector:
        if msgtype == JOINT_STATE:
            return _JointVector(bag, spec.topic, (spec.field,), spec.joints)
        return _ArrayVector(bag, spec.topic, spec.names)

    def _streams(self) -> list[str]:
        return [*self.recipe.cameras, "state", "action"]

    def _max_ages(self) -> dict[str, float]:
        r = self.recipe
        ages = {name: r.age_limit(cam) for name, cam in r.cameras.items()}
        return {**ages, "state": r.age_limit(r.state), "action": r.age_limit(r.action)}

    def _plan(self, bag: Path, index: dict[str, _Index]) -> tuple[list[tuple[Resampled, dict]], dict]:
        """Ticks per episode; each camera pick turned into the ordinal of the message in scan order."""
        recipe = self.recipe
        sorted_ = {name: entry.sorted() for name, entry in index.items()}
        times = {name: t for name, (t, _) in sorted_.items()}
        plans, stale, discarded = [], 0, 0
        for lo, hi in split_points(times.values(), recipe.split_gap):
            res = resample(times, recipe.fps, self._max_ages(), recipe.on_stale, lo, hi)
            stale, discarded = stale + res.stale, discarded + res.discarded
            if res.ticks.size:
                ordinals = {name: sorted_[name][1][res.picks[name]] for name in self._streams()}
                plans.append((res, ordinals))
        if not plans:
            raise DataError(f"{bag}: no tick on the {recipe.fps:g} fps grid has a fresh message on every "
                            f"topic of {recipe.source} (check max_age and the topics' rates)")
        stat = {"bag": str(bag), "episodes": len(plans), "frames": sum(p.ticks.size for p, _ in plans),
                "stale_ticks_dropped": stale, "ticks_discarded": discarded,
                "messages": {name: len(entry.times) for name, entry in index.items()}}
        return plans, stat

    def _episodes(self, bag: Path, stream, index: dict[str, _Index], plans, state_vec, action_vec
                  ) -> Iterator[Episode]:
        """Pass two: decode the picked frames in scan order; yield each episode once complete."""
        recipe = self.recipe
        frames = {name: _Frame(bag, cam) for name, cam in recipe.cameras.items()}
        # Per camera: ordinal -> [(episode, rows)]; and the last ordinal each episode needs.
        wanted: dict[str, dict[int, list[tuple[int, np.ndarray]]]] = {name: {} for name in recipe.cameras}
        last_needed = []
        for ep, (_, ordinals) in enumerate(plans):
            for name in recipe.cameras:
                order = np.argsort(ordinals[name], kind="stable")
                unique, starts = np.unique(ordinals[name][order], return_index=True)
                for ordinal, rows in zip(unique, np.split(order, starts[1:])):
                    wanted[name].setdefault(int(ordinal), []).append((ep, rows))
            last_needed.append({name: int(ordinals[name].max()) for name in recipe.cameras})
        states = np.stack(index["state"].values).astype(np.float32)
        actions = np.stack(index["action"].values).astype(np.float32)
        images: dict[int, dict[str, np.ndarray]] = {}

        def array(ep: int, name: str) -> np.ndarray:
            arrays = images.setdefault(ep, {})
            if name not in arrays:
                h, w = recipe.cameras[name].resize
                arrays[name] = np.empty((plans[ep][0].ticks.size, h, w, 3), np.uint8)
            return arrays[name]

        # JPEG decoding and resizing release the GIL: a few threads overlap them with reading.
        pending: deque = deque()  # (future image, [(array, rows)])

        def settle(limit: int) -> None:
            while len(pending) > limit:
                future, targets = pending.popleft()
                image = future.result()
                for target, rows in targets:
                    target[rows] = image

        cams_of: dict[str, list[str]] = {}
        for name, cam in recipe.cameras.items():
            cams_of.setdefault(cam.topic, []).append(name)
        seen = {topic: 0 for topic in cams_of}
        next_ep = 0
        with ThreadPoolExecutor(DECODE_THREADS) as pool:
            for topic, log_ns, payload in stream.scan(set(cams_of)):
                ordinal = seen[topic]
                seen[topic] += 1
                msg = None
                for name in cams_of[topic]:
                    uses = wanted[name].get(ordinal)
                    if uses:
                        msg = stream.decode(payload) if msg is None else msg
                        future = pool.submit(frames[name], msg, _stamp_ns(msg) or log_ns)
                        pending.append((future, [(array(ep, name), rows) for ep, rows in uses]))
                        settle(IN_FLIGHT)
                while next_ep < len(plans) and all(
                        seen[recipe.cameras[n].topic] > last_needed[next_ep][n] for n in recipe.cameras):
                    settle(0)
                    _, ordinals = plans[next_ep]
                    yield Episode(
                        actions=actions[ordinals["action"]], states=states[ordinals["state"]],
                        images=images.pop(next_ep), task=recipe.task,
                        action_names=action_vec.names, state_names=state_vec.names,
                        source=str(bag) if len(plans) == 1 else f"{bag}#{next_ep}")
                    next_ep += 1
        if next_ep < len(plans):
            raise DataError(f"{bag}: the bag ended before all picked camera frames were read again")
