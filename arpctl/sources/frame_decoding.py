"""Pass two over a bag: decode the camera frames the ticks picked and yield the episodes, in parts.

Each episode is cut into parts of PART_FRAMES ticks; a part's arrays exist only from its first
decoded frame until it is yielded, so memory does not grow with the recording's length. Frames
decode in a few threads (JPEG decoding and resizing release the GIL) while the bag is read; the
pixels never depend on which thread finishes first (see ros_messages.Frame).
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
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


def decode_episodes(recipe: Recipe, bag: Path, reader: Bag, plans, index, state_vec, action_vec,
                    stat: dict) -> Iterator[Episode]:
    """Yield the planned episodes (in parts); count corrupt frames into `stat` as they are met."""
    cameras = list(recipe.cameras)
    frames = {name: Frame(bag, cam) for name, cam in recipe.cameras.items()}
    parts = [(ep, a, min(a + PART_FRAMES, res.ticks.size))
             for ep, (res, _) in enumerate(plans) for a in range(0, res.ticks.size, PART_FRAMES)]
    # Per camera: message ordinal -> [(part, rows in the part)]; and the last ordinal each part needs.
    wanted: dict[str, dict[int, list[tuple[int, np.ndarray]]]] = {name: {} for name in cameras}
    last_needed = []
    for p, (ep, a, b) in enumerate(parts):
        ordinals = plans[ep][1]
        for name in cameras:
            picks = ordinals[name][a:b]
            order = np.argsort(picks, kind="stable")
            unique, starts = np.unique(picks[order], return_index=True)
            for ordinal, rows in zip(unique, np.split(order, starts[1:])):
                wanted[name].setdefault(int(ordinal), []).append((p, rows))
        last_needed.append({name: int(ordinals[name][a:b].max()) for name in cameras})
    states = index["state"].values.array().astype(np.float32, copy=False)
    actions = index["action"].values.array().astype(np.float32, copy=False)
    images: dict[int, dict[str, np.ndarray]] = {}
    bad: dict[int, np.ndarray] = {}
    yielded = [0] * len(plans)

    def array(p: int, name: str) -> np.ndarray:
        arrays = images.setdefault(p, {})
        if name not in arrays:
            h, w = recipe.cameras[name].resize
            arrays[name] = np.empty((parts[p][2] - parts[p][1], h, w, 3), np.uint8)
        return arrays[name]

    def corrupt(err: DataError, targets) -> None:
        if recipe.on_corrupt != "skip":
            raise DataError(f"{err}; {SKIP_HINT}") from None
        stat["corrupt_images"] += 1
        for p, _, rows in targets:
            mask = bad.setdefault(p, np.zeros(parts[p][2] - parts[p][1], bool))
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
        ep, a, b = parts[p]
        ordinals = plans[ep][1]
        arrays = images.pop(p, {})
        for name in cameras:  # a camera none of whose frames here decoded: every row is dropped
            if name not in arrays:
                images[p] = arrays
                array(p, name)
                images.pop(p)
        keep = ~bad.pop(p, np.zeros(b - a, bool))
        last = b == plans[ep][0].ticks.size
        yielded[ep] += int(keep.sum())
        if not keep.any() and not (last and yielded[ep]):
            return None  # nothing left of this part; an episode that kept frames still gets its end
        return Episode(actions=actions[ordinals["action"][a:b]][keep], states=states[ordinals["state"][a:b]][keep],
                       images={name: arrays[name][keep] for name in cameras}, task=recipe.task,
                       action_names=action_vec.names, state_names=state_vec.names,
                       source=str(bag) if len(plans) == 1 else f"{bag}#{ep}", continued=not last)

    cams_of: dict[str, list[str]] = {}
    for name, cam in recipe.cameras.items():
        cams_of.setdefault(cam.topic, []).append(name)
    seen = {topic: 0 for topic in cams_of}
    next_part = 0
    with ThreadPoolExecutor(DECODE_THREADS) as pool:
        def ready(p: int) -> bool:
            return all(seen[recipe.cameras[n].topic] > last_needed[p][n] for n in cameras)

        for topic, log_ns, raw in reader.scan(set(cams_of)):
            ordinal = seen[topic]
            seen[topic] += 1
            uses = [(name, [(p, name, rows) for p, rows in wanted[name][ordinal]])
                    for name in cams_of[topic] if ordinal in wanted[name]]
            if uses:
                try:
                    msg = reader.decode(topic, raw)
                except CorruptMessage as err:
                    settle(0)  # keep the counts in scan order
                    corrupt(DataError(f"{err} at t={log_ns / 1e9:.6f} s"), [t for _, ts in uses for t in ts])
                else:
                    for name, targets in uses:
                        pending.append((pool.submit(frames[name], msg, stamp_ns(msg) or log_ns), targets))
                        settle(IN_FLIGHT)
            while next_part < len(parts) and ready(next_part):
                settle(0)
                episode = part_episode(next_part)
                next_part += 1
                if episode is not None:
                    yield episode
        settle(0)
    if next_part < len(parts):
        raise DataError(f"{bag}: the bag ended before all picked camera frames were read again")
    stat["frames"] -= stat["frames_dropped_corrupt"]
