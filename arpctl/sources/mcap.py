"""ROS 2 bags (rosbag2 folders, bare .mcap or .db3 files) -> Episodes on a fixed fps grid, per a Recipe.

Two passes over each bag: the first reads every timestamp (and checks every joint and action
message) and plans the ticks; the second decodes only the messages that the ticks pick (camera
frames in a few threads), straight into arrays of at most PART_FRAMES frames, and yields each
part as soon as its frames are in (a long episode comes in parts, `Episode.continued`). Between
the passes a bag costs 8 bytes a message (its time) and a few per tick, so memory stays flat
whatever the recording's length.

What a bag lost is counted per bag in `McapSource.stats`: ticks without a fresh message, ticks
a corrupt chunk may have changed, frames whose image is corrupt, topics that start late or end
early (and the frames that costs), service-event topics skipped.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from arpctl.data.episode import Episode
from arpctl.sources.frame_decoding import SKIP_HINT, decode_episodes
from arpctl.sources.recipe import ActionSpec, Recipe
from arpctl.sources.ros_messages import ArrayVector, JointVector, stamp_ns
from arpctl.sources.rosbag2 import SALVAGE_HINT, Bag, BagError, CorruptMessage, Damage, is_service_event
from arpctl.util.errors import DataError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
ARRAYS = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
CAMERA_TYPES = (IMAGE, COMPRESSED_IMAGE)
ACTION_TYPES = (*ARRAYS, JOINT_STATE)
BAG_SUFFIXES = (".mcap", ".db3")


def find_bags(paths: Iterable[str | Path]) -> list[Path]:
    """Each path is a rosbag2 folder, a bare .mcap, or a folder holding such bags (one episode each)."""
    bags: list[Path] = []
    for path in map(Path, paths):
        if path.is_file():
            if path.suffix not in BAG_SUFFIXES:
                raise DataError(f"{path}: expected a .mcap or .db3 file, or a rosbag2 folder")
            bags.append(path)
        elif (path / "metadata.yaml").is_file():
            bags.append(path)
        elif path.is_dir():
            inner = sorted(p for p in path.iterdir()
                           if (p.is_file() and p.suffix in BAG_SUFFIXES) or (p / "metadata.yaml").is_file())
            if not inner:
                raise DataError(f"{path}: not a rosbag2 folder (no metadata.yaml) and holds no bags")
            bags.extend(inner)
        else:
            raise DataError(f"{path}: not found")
    return bags


@dataclass
class SalvageReport:
    """What a salvaging read recovered from a damaged bag. None: not knowable (no metadata)."""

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
        inside = within(t, lo, hi)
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


def within(t: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """The part of sorted `t` in [lo, hi]: a view, where a mask would copy every message's time."""
    return t[np.searchsorted(t, lo, side="left"): np.searchsorted(t, hi, side="right")]


def split_points(times: Iterable[np.ndarray], gap: float | None) -> list[tuple[int, int]]:
    """[lo, hi] ns spans separated by more than `gap` seconds with no message on any topic."""
    times = [t for t in times if t.size]
    if gap is None:  # one span: no need to merge every message's time
        return [(min(int(t.min()) for t in times), max(int(t.max()) for t in times))]
    merged = np.concatenate(times)
    merged.sort()  # in place: one copy of every time, not two
    if merged.size < 2:
        return [(int(merged[0]), int(merged[-1]))]
    cuts = np.flatnonzero(np.diff(merged) > gap * 1e9)
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts, [merged.size - 1]])
    return [(int(merged[a]), int(merged[b])) for a, b in zip(starts, ends)]




def damaged_ticks(ticks: np.ndarray, pick_times: dict[str, np.ndarray], topic_of: dict[str, str],
                  damage: Iterable[Damage]) -> np.ndarray:
    """(T,) bool: ticks whose latest message on some stream may have been lost in a damaged span.

    A tick at or after a span's start whose pick comes from before the span might have picked a
    lost message instead; a pick from after the span is the true latest, whatever was lost.
    """
    bad = np.zeros(ticks.shape, bool)
    for d in damage:
        if d.start_ns is None or d.to_end:  # the grid already ends at the last message read
            continue
        for stream, picked in pick_times.items():
            if d.topics is None or topic_of[stream] in d.topics:
                bad |= (picked < d.start_ns) & (ticks >= d.start_ns)
    return bad


# -- the source ----------------------------------------------------------------------------------

@dataclass
class _Index:
    """Pass one's result for one stream: the time of each message it kept, in scan order.

    A message's ordinal (its place among its topic's messages in scan order: what pass two
    counts) is its place here, plus the corrupt messages skipped before it (`skipped`, rare). No
    vector is kept: pass two decodes again the messages the ticks pick (at 30 fps, 15% of a 200 Hz
    topic's), where keeping every row cost its bytes for every message of the recording.
    """

    # an int64 array, not a list: 8 bytes a message, where an hour of 200 Hz topics is millions of them
    times: array = field(default_factory=lambda: array("q"))
    skipped: list[int] = field(default_factory=list)          # ordinals of messages dropped as corrupt

    def sorted(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The times in time order, and that order (None: scan order is time order; no copy then)."""
        times = np.frombuffer(self.times, dtype=np.int64) if self.times else np.zeros(0, np.int64)
        if np.all(times[1:] >= times[:-1]):
            return times, None
        order = np.argsort(times, kind="stable")
        return times[order], order

    def ordinals(self, positions: np.ndarray) -> np.ndarray:
        """Places in `times` (scan order) -> the messages' ordinals."""
        if not self.skipped:
            return positions
        skipped = np.asarray(self.skipped, np.int64)
        # the message at place k comes after the j-th skipped one when k >= skipped[j] - j
        return positions + np.searchsorted(skipped - np.arange(skipped.size), positions, side="right")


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

    def _open(self, bag: Path) -> Bag:
        try:
            return Bag(bag, salvage=self.salvage, on_corrupt=self.recipe.on_corrupt)
        except BagError as err:
            hint = f"; {SALVAGE_HINT}" if err.salvageable and not self.salvage else ""
            raise DataError(f"{err}{hint}") from None

    def _bag(self, bag: Path) -> Iterator[Episode]:
        reader = self._open(bag)
        try:
            if not self.salvage:  # a salvaged bag tells its topics only while it is read
                self._check_topics(bag, reader.topics)
            try:
                index, state_vec, action_vec, corrupt = self._index(bag, reader)
            except BagError as err:
                raise DataError(str(err)) from None
            if self.salvage:
                report = self._salvage_report(bag, reader)
                self.salvage_reports.append(report)
                if self.on_salvage:
                    self.on_salvage(report)
                if report.messages_recovered == 0:
                    raise DataError(f"{bag}: nothing readable before the damage ({report.error})")
                self._check_topics(bag, reader.topics)
            self._check_counts(bag, index)
            plans, stat = self._plan(bag, index, reader.damage)
            del index  # pass two needs only the plans: every message's time goes before the frames come
            stat.update({"corrupt_messages": corrupt,
                         "service_event_topics_skipped": reader.service_event_topics})
            self.stats.append(stat)
            yield from decode_episodes(self.recipe, bag, reader, plans, state_vec, action_vec, stat)
        finally:
            reader.close()

    def _salvage_report(self, bag: Path, reader: Bag) -> SalvageReport:
        lost = [d for d in reader.damage if d.to_end]
        report = SalvageReport(bag=str(bag), damaged=bool(lost), error=lost[0].error if lost else "",
                               bytes_dropped=reader.bytes_dropped, messages_recovered=reader.messages_read)
        meta = reader.layout.metadata
        if meta and lost:
            total = meta.get("message_count")
            if isinstance(total, int):
                report.messages_dropped = max(total - reader.messages_read, 0)
            try:
                end_ns = meta["starting_time"]["nanoseconds_since_epoch"] + meta["duration"]["nanoseconds"]
                if reader.last_ns is not None:
                    report.seconds_dropped = max(end_ns - reader.last_ns, 0) / 1e9
            except (KeyError, TypeError):
                pass
        return report

    def _expected_types(self) -> dict[str, tuple[str, ...]]:
        r = self.recipe
        expected = {c.topic: CAMERA_TYPES for c in r.cameras.values()}
        expected[r.state.topic] = (JOINT_STATE,)
        # A topic both state and action must be a JointState.
        expected[r.action.topic] = expected.get(r.action.topic, ACTION_TYPES)
        return expected

    def _check_type(self, bag: Path, topic: str, msgtype: str) -> None:
        types = self._expected_types()[topic]
        if is_service_event(topic, msgtype):
            raise DataError(f"{bag}: topic {topic!r} (from {self.recipe.source}) records service events "
                            f"({msgtype}), expected {' or '.join(types)}")
        if msgtype not in types:
            raise DataError(f"{bag}: topic {topic!r} is {msgtype}, expected {' or '.join(types)}")

    def _check_topics(self, bag: Path, topics: dict[str, str]) -> None:
        for topic in self.recipe.topics:
            if topic not in topics:
                raise DataError(f"{bag}: topic {topic!r} (from {self.recipe.source}) not found; "
                                f"the bag has: {self._have(topics)}")
            self._check_type(bag, topic, topics[topic])

    @staticmethod
    def _have(topics: dict[str, str]) -> str:
        return ", ".join(f"{t} ({topics[t]})" for t in sorted(topics)) or "no topics"

    def _check_counts(self, bag: Path, index: dict[str, "_Index"]) -> None:
        """Counted in the files as they were read (metadata.yaml's counts can be wrong)."""
        for name, entry in index.items():
            if not entry.times:
                topic = self._topic_of()[name]
                raise DataError(f"{bag}: topic {topic!r} (from {self.recipe.source}) has no messages")

    def _topic_of(self) -> dict[str, str]:
        r = self.recipe
        return {**{name: cam.topic for name, cam in r.cameras.items()},
                "state": r.state.topic, "action": r.action.topic}

    def _index(self, bag: Path, reader: Bag) -> tuple[dict[str, _Index], JointVector, Any, int]:
        """Pass one: every timestamp; every state and action message checked; the corrupt ones counted."""
        recipe = self.recipe
        state_vec = JointVector(bag, recipe.state.topic, recipe.state.fields, recipe.state.joints)
        action_vec = None
        index = {name: _Index() for name in self._streams()}
        names_of: dict[str, list[str]] = {}
        for name, topic in self._topic_of().items():
            names_of.setdefault(topic, []).append(name)
        header_clock = recipe.time_base == "header"
        seen = {topic: 0 for topic in names_of}
        corrupt = 0
        for topic, log_ns, raw in reader.scan(set(names_of)):
            names = names_of[topic]
            ordinal = seen[topic]
            seen[topic] += 1
            if ordinal == 0:  # first sight: a salvaged bag tells its types only now
                self._check_type(bag, topic, reader.topics[topic])
            if action_vec is None and "action" in names:
                action_vec = self._action_vector(bag, recipe.action, reader.topics[topic])
            msg = None
            if header_clock or "state" in names or "action" in names:
                try:
                    msg = reader.decode(topic, raw)
                except CorruptMessage as err:
                    if recipe.on_corrupt != "skip":
                        raise DataError(f"{err} at t={log_ns / 1e9:.6f} s; {SKIP_HINT}") from None
                    corrupt += 1
                    for name in names:
                        index[name].skipped.append(ordinal)
                    continue
            stamp = stamp_ns(msg) if header_clock else None
            t_ns = log_ns if stamp is None else stamp
            # every message is checked (a bad one is an error whichever ticks pick it); the vectors
            # themselves are made again in pass two, for the messages the ticks pick
            if "state" in names:
                state_vec(msg, t_ns)
            if "action" in names:
                action_vec(msg, t_ns)
            for name in names:
                index[name].times.append(t_ns)
        return index, state_vec, action_vec, corrupt

    @staticmethod
    def _action_vector(bag: Path, spec: ActionSpec, msgtype: str) -> JointVector | ArrayVector:
        if msgtype == JOINT_STATE:
            return JointVector(bag, spec.topic, (spec.field,), spec.joints)
        return ArrayVector(bag, spec.topic, spec.names)

    def _streams(self) -> list[str]:
        return [*self.recipe.cameras, "state", "action"]

    def _max_ages(self) -> dict[str, float]:
        r = self.recipe
        ages = {name: r.age_limit(cam) for name, cam in r.cameras.items()}
        return {**ages, "state": r.age_limit(r.state), "action": r.age_limit(r.action)}

    def _plan(self, bag: Path, index: dict[str, _Index], damage: list[Damage]
              ) -> tuple[list[tuple[np.ndarray, dict[str, np.ndarray]]], dict]:
        """Per episode: its ticks, and per stream the ordinal of the message each tick picks."""
        recipe = self.recipe
        sorted_ = {name: entry.sorted() for name, entry in index.items()}
        times = {name: t for name, (t, _) in sorted_.items()}
        topic_of = self._topic_of()
        plans, stale, discarded, damaged = [], 0, 0, 0
        late: dict[str, dict] = {}
        early: dict[str, dict] = {}
        for lo, hi in split_points(times.values(), recipe.split_gap):
            res = resample(times, recipe.fps, self._max_ages(), recipe.on_stale, lo, hi)
            stale, discarded = stale + res.stale, discarded + res.discarded
            _edge_losses(times, lo, hi, recipe.fps, topic_of, self._max_ages(), late, early)
            bad = damaged_ticks(res.ticks, {n: times[n][p] for n, p in res.picks.items()}, topic_of, damage)
            if bad.any():
                damaged += int(bad.sum())
                res = Resampled(res.ticks[~bad], {n: p[~bad] for n, p in res.picks.items()},
                                res.stale, res.discarded)
            if res.ticks.size:
                plans.append((res.ticks, {name: _ordinals(index[name], sorted_[name][1], res.picks[name])
                                          for name in self._streams()}))
        if not plans:
            raise DataError(f"{bag}: no tick on the {recipe.fps:g} fps grid has a fresh message on every "
                            f"topic of {recipe.source} (check max_age and the topics' rates)")
        stat = {"bag": str(bag), "episodes": len(plans), "frames": sum(ticks.size for ticks, _ in plans),
                "stale_ticks_dropped": stale, "ticks_discarded": discarded,
                "messages": {name: len(entry.times) for name, entry in index.items()},
                "started_late": late, "ended_early": early,
                "damage": [_damage_record(d) for d in damage], "ticks_dropped_damage": damaged,
                "corrupt_images": 0, "frames_dropped_corrupt": 0}
        return plans, stat


def _ordinals(entry: _Index, order: np.ndarray | None, picks: np.ndarray) -> np.ndarray:
    """Picks (places in the sorted times) -> the picked messages' ordinals in scan order."""
    return entry.ordinals(picks if order is None else order[picks])


def _edge_losses(times: dict[str, np.ndarray], lo: int, hi: int, fps: float, topic_of: dict[str, str],
                 max_age: dict[str, float], late: dict, early: dict) -> None:
    """The grid runs from the last stream's first message to the first stream's last one: count the
    ticks a stream that starts late or ends early costs, against the span all streams cover together.
    A gap within the stream's max_age is its message rate, not a loss, and is not counted."""
    inside = {n: within(t, lo, hi) for n, t in times.items()}
    if any(t.size == 0 for t in inside.values()):
        return
    first = {n: int(t[0]) for n, t in inside.items()}
    last = {n: int(t[-1]) for n, t in inside.items()}
    t0, t_end = max(first.values()), min(last.values())
    lo_all, hi_all = min(first.values()), max(last.values())

    def ticks(a: int, b: int) -> int:  # grid ticks from a up to b
        return int(np.floor((b - a) * fps / 1e9 + 1e-9)) + 1 if b >= a else 0

    for table, stream, gap, lost in (
            (late, max(first, key=first.get), t0 - lo_all, ticks(lo_all, t_end) - ticks(t0, t_end)),
            (early, min(last, key=last.get), hi_all - t_end, ticks(t0, hi_all) - ticks(t0, t_end))):
        if lost > 0 and gap > max_age[stream] * 1e9:
            entry = table.setdefault(stream, {"topic": topic_of[stream], "seconds": 0.0, "frames_lost": 0})
            entry["seconds"] = round(entry["seconds"] + gap / 1e9, 6)
            entry["frames_lost"] += lost


def _damage_record(d: Damage) -> dict:
    return {"file": d.file, "error": d.error,
            "from_s": None if d.start_ns is None else d.start_ns / 1e9,
            "to_s": None if d.end_ns is None else d.end_ns / 1e9,
            "topics": None if d.topics is None else sorted(d.topics), "to_end": d.to_end}
