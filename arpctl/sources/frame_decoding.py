"""Pass two over a bag: decode the messages the ticks picked and yield the episodes, in parts.

Each episode is cut into parts of PART_FRAMES ticks; a part's arrays exist only from its first
decoded message until it is yielded, and which ticks picked which message is held in arrays (a
few bytes a tick, no Python object each), so memory does not grow with the recording's length.
Frames decode in a few threads (JPEG decoding and resizing release the GIL) while the bag is
read; the pixels never depend on which thread finishes first (see ros_messages.Frame). Joint and
action messages are small: they decode in the reading thread, into the part's float32 rows.
"""

from __future__ import annotations

import bisect
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from itertools import accumulate
from pathlib import Path
from typing import Iterator

import numpy as np

from arpctl.data.episode import Episode
from arpctl.sources.recipe import Recipe
from arpctl.sources.ros_messages import CorruptImage, Frame, stamp_ns
from arpctl.sources.rosbag2 import Bag, CorruptMessage
from arpctl.util.errors import DataError

DECODE_THREADS = min(4, os.cpu_count() or 1)
IN_FLIGHT = 64  # frames decoding at once: bounds the memory of messages held for the threads
PART_FRAMES = 256  # frames per yielded part of an episode: bounds the memory of decoded frames
SKIP_HINT = 'on_corrupt = "skip" in the recipe drops the frames it is in'


class _Parts:
    """The episodes' ticks cut into parts of at most PART_FRAMES, ticks numbered across the bag."""

    def __init__(self, lengths: list[int]):
        self.spans = [(ep, a, min(a + PART_FRAMES, n)) for ep, n in enumerate(lengths)
                      for a in range(0, n, PART_FRAMES)]
        first_tick = [0, *accumulate(lengths)]
        self.starts = [first_tick[ep] + a for ep, a, _ in self.spans]   # one int a part: a plain list

    def size(self, p: int) -> int:
        return self.spans[p][2] - self.spans[p][1]

    def rows(self, ticks: list[int]) -> list[tuple[int, list[int]]]:
        """Tick numbers (ascending) -> [(part, rows in the part)], parts in order."""
        out: list[tuple[int, list[int]]] = []
        for tick in ticks:
            p = bisect.bisect_right(self.starts, tick) - 1
            if not out or out[-1][0] != p:
                out.append((p, []))
            out[-1][1].append(tick - self.starts[p])
        return out


class _Picks:
    """Which ticks picked each message of one stream: tick numbers sorted by the ordinal they picked.

    Two arrays where a dict of lists cost a few hundred bytes a tick. Pass two reads ordinals
    0, 1, 2, ... and asks for each in turn, so one cursor walks the sorted ordinals. Per message it
    only indexes the arrays: a numpy search there (which lets go of the GIL) left the reading
    thread waiting on the decoding threads, ~60 us a message.
    """

    def __init__(self, ordinals: np.ndarray):
        self.ticks = np.argsort(ordinals, kind="stable")
        self.ordinals = ordinals[self.ticks]
        self.next = 0

    def take(self, ordinal: int) -> list[int]:
        """The ticks (ascending) that picked this message; call for every ordinal, in order."""
        start = end = self.next
        while end < self.ordinals.size and self.ordinals[end] == ordinal:
            end += 1
        self.next = end
        return self.ticks[start:end].tolist()


def decode_episodes(recipe: Recipe, bag: Path, reader: Bag, plans, state_vec, action_vec,
                    stat: dict) -> Iterator[Episode]:
    """Yield the planned episodes (in parts); count corrupt frames into `stat` as they are met.

    `plans`: per episode, its ticks and per stream the ordinal of the message each tick picks.
    """
    cameras = list(recipe.cameras)
    vectors = {"state": state_vec, "action": action_vec}
    topic_of = {**{name: cam.topic for name, cam in recipe.cameras.items()},
                "state": recipe.state.topic, "action": recipe.action.topic}
    lengths = [ticks.size for ticks, _ in plans]
    parts = _Parts(lengths)
    picks = {name: _Picks(np.concatenate([ordinals[name] for _, ordinals in plans])) for name in topic_of}
    last_needed = [{name: int(plans[ep][1][name][a:b].max()) for name in topic_of}
                   for ep, a, b in parts.spans]
    row_shape = {**{name: (*cam.resize, 3) for name, cam in recipe.cameras.items()},
                 **{name: (len(vec.names),) for name, vec in vectors.items()}}
    frames = {name: Frame(bag, cam) for name, cam in recipe.cameras.items()}
    arrays: dict[int, dict[str, np.ndarray]] = {}   # part -> stream -> its rows, while it fills
    bad: dict[int, np.ndarray] = {}
    yielded = [0] * len(plans)

    def new_array(p: int, name: str) -> np.ndarray:
        dtype = np.uint8 if name in recipe.cameras else np.float32  # float32: what the dataset stores
        return np.empty((parts.size(p), *row_shape[name]), dtype)

    def array(p: int, name: str) -> np.ndarray:
        held = arrays.setdefault(p, {})
        if name not in held:
            held[name] = new_array(p, name)
        return held[name]

    def corrupt(err: DataError, targets) -> None:
        if recipe.on_corrupt != "skip":
            raise DataError(f"{err}; {SKIP_HINT}") from None
        stat["corrupt_images"] += 1
        for p, _, rows in targets:
            mask = bad.setdefault(p, np.zeros(parts.size(p), bool))
            stat["frames_dropped_corrupt"] += int((~mask[rows]).sum())
            mask[rows] = True

    pending: deque = deque()  # (future image, [(part, camera, rows)])

    def settle(limit: int) -> None:
        while len(pending) > limit:
            future, targets = pending.popleft()
            try:
                image = future.result()
            except CorruptImage as err:
                corrupt(err, targets)
                continue
            for p, name, rows in targets:
                array(p, name)[rows] = image

    def part_episode(p: int) -> Episode | None:
        ep, a, b = parts.spans[p]
        held = arrays.pop(p, {})
        for name in cameras:  # a camera none of whose frames here decoded: every row is dropped
            if name not in held:
                held[name] = new_array(p, name)
        keep = ~bad.pop(p, np.zeros(b - a, bool))
        last = b == lengths[ep]
        yielded[ep] += int(keep.sum())
        if not keep.any() and not (last and yielded[ep]):
            return None  # nothing left of this part; an episode that kept frames still gets its end
        # a mask that keeps every row would copy the part's frames (tens of MB) for nothing
        rows = slice(None) if keep.all() else keep
        return Episode(actions=held["action"][rows], states=held["state"][rows],
                       images={name: held[name][rows] for name in cameras}, task=recipe.task,
                       action_names=action_vec.names, state_names=state_vec.names,
                       source=str(bag) if len(plans) == 1 else f"{bag}#{ep}", continued=not last)

    def place(pool: ThreadPoolExecutor, topic: str, log_ns: int, raw: bytes, uses) -> None:
        """Decode one picked message into the rows of every tick that picked it."""
        try:
            msg = reader.decode(topic, raw)
        except CorruptMessage as err:
            if any(name in vectors for name, _ in uses):  # joints and actions deserialized in pass one
                raise DataError(f"{err} at t={log_ns / 1e9:.6f} s, where the first pass read it "
                                f"(did the bag change while it was converted?)") from None
            settle(0)  # keep the counts in scan order
            corrupt(DataError(f"{err} at t={log_ns / 1e9:.6f} s"),
                    [(p, name, rows) for name, targets in uses for p, rows in targets])
            return
        t_ns = stamp_ns(msg) or log_ns
        for name, targets in uses:
            if name in vectors:
                value = vectors[name](msg, t_ns)
                for p, rows in targets:
                    array(p, name)[rows] = value
            else:
                future = pool.submit(frames[name], msg, t_ns)
                pending.append((future, [(p, name, rows) for p, rows in targets]))
                settle(IN_FLIGHT)

    names_of: dict[str, list[str]] = {}
    for name, topic in topic_of.items():
        names_of.setdefault(topic, []).append(name)
    seen = {topic: 0 for topic in names_of}
    next_part = 0
    with ThreadPoolExecutor(DECODE_THREADS) as pool:
        def ready(p: int) -> bool:
            return all(seen[topic_of[n]] > last_needed[p][n] for n in topic_of)

        for topic, log_ns, raw in reader.scan(set(names_of)):
            ordinal = seen[topic]
            seen[topic] += 1
            uses = []
            for name in names_of[topic]:  # every stream's cursor sees every ordinal
                ticks = picks[name].take(ordinal)
                if ticks:
                    uses.append((name, parts.rows(ticks)))
            if uses:
                place(pool, topic, log_ns, raw, uses)
            while next_part < len(parts.spans) and ready(next_part):
                settle(0)
                episode = part_episode(next_part)
                next_part += 1
                if episode is not None:
                    yield episode
        settle(0)
    if next_part < len(parts.spans):
        raise DataError(f"{bag}: the bag ended before all picked messages were read again")
    stat["frames"] -= stat["frames_dropped_corrupt"]
