"""Fixture generators: LIBERO-layout HDF5 files (h5py) and multi-rate ROS 2 bags (rosbags writer).

Values encode where they came from, so tests can check which message landed on which frame:
- an action recorded at time t (seconds from the bag start) is [t, k] (k: its index);
- joint jX has position X + t and velocity -X;
- camera frame k is flat grey 20 + 6 * (k % 35) with a marker block in its top-left corner.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

START_NS = 1_700_000_000 * 1_000_000_000
MARKER = (255, 0, 0)
UNDECODABLE = b"\x00\x01\x00\x00\x07"  # a CDR header and one byte: no message type deserializes from it


def at_ns(t: float) -> int:
    """Log time of an event t seconds after the bag start."""
    return START_NS + int(round(t * 1e9))


def frame_grey(k: int) -> int:
    return 20 + 6 * (k % 35)


def marked_image(height: int, width: int, grey: int) -> np.ndarray:
    """Upright RGB image: flat grey with a red block in the top-left quarter."""
    image = np.full((height, width, 3), grey, np.uint8)
    image[: height // 4, : width // 4] = MARKER
    return image


def grey_of(frames: np.ndarray) -> np.ndarray:
    """Background grey of (T, h, w, 3) frames, read away from the marker."""
    h, w = frames.shape[1:3]
    return frames[:, h // 2:, w // 2:].reshape(len(frames), -1).mean(axis=1)


def ordinal_of(grey: float) -> int:
    return int(round((grey - 20) / 6))


# -- LIBERO ----------------------------------------------------------------------------------------

# a LIBERO-90 file name: the scene prefix and "_demo" suffix the converter strips from the task
STOVE = "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"


def write_libero(path: Path, instruction: str, *, demos: int = 2, steps: int = 6, size: int = 16,
                 nan_at: tuple[int, int] | None = None, drop_obs: str | None = None,
                 problem_info: bool = True) -> Path:
    """A LIBERO-layout file; images stored upside down as LIBERO does (rotated 180 degrees)."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        if problem_info:
            data.attrs["problem_info"] = json.dumps({"language_instruction": instruction,
                                                     "problem_name": "libero_tabletop_manipulation"})
        data.attrs["env_args"] = json.dumps({"env_kwargs": {"control_freq": 20}})
        data.attrs["num_demos"] = demos
        data.attrs["total"] = demos * steps
        for d in range(demos):
            demo = data.create_group(f"demo_{d}")
            t = np.arange(steps, dtype=np.float64)[:, None]
            actions = d * 100 + t * 10 + np.arange(7)[None, :]
            if nan_at is not None and nan_at[0] == d:
                actions[nan_at[1], 2] = np.nan
            demo.create_dataset("actions", data=actions)
            obs = demo.create_group("obs")
            upright = np.stack([marked_image(size, size, frame_grey(k)) for k in range(steps)])
            stored = upright[:, ::-1, ::-1]
            wrist = upright.copy()
            wrist[:, -size // 4:, -size // 4:] = (0, 0, 255)  # wrist: blue block at bottom-right
            obs_data = {
                "agentview_rgb": stored,
                "eye_in_hand_rgb": wrist[:, ::-1, ::-1],
                "joint_states": d + t * 0.01 + np.arange(7)[None, :],
                "gripper_states": np.hstack([t * 0.001, -t * 0.001]),
                "ee_pos": np.zeros((steps, 3)),
                "ee_ori": np.zeros((steps, 3)),
                "ee_states": np.zeros((steps, 6)),
            }
            for key, value in obs_data.items():
                if key != drop_obs:
                    obs.create_dataset(key, data=value)
            demo.create_dataset("rewards", data=np.zeros(steps))
            demo.create_dataset("dones", data=np.eye(1, steps, steps - 1)[0])
    return path


# -- ROS 2 bags ------------------------------------------------------------------------------------

def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def write_bag(path: Path, *, duration: float = 1.0, cameras: tuple[str, ...] = ("/cam/front",),
              camera_hz: float = 30.0, camera_offset: float = 0.005, image: str = "jpeg",
              size: tuple[int, int] = (48, 64), joints: tuple[str, ...] = ("j2", "j0", "j1"),
              joint_hz: float = 200.0, action_hz: float = 200.0, action_type: str = "array",
              camera_latency: float = 0.0, gaps: tuple[tuple[float, float], ...] = (),
              camera_outage: tuple[float, float] | None = None, corrupt_frame: int | None = None,
              flipped_frame: int | None = None, action_until: float | None = None,
              extra_topic: bool = False, service_events: bool = False, storage: str = "mcap",
              compression: str | None = None, split_at: float | None = None, texture: bool = False,
              undecodable: dict[str, tuple[int, ...]] | None = None) -> Path:
    """A rosbag2 folder (metadata.yaml + .mcap or .db3) with cameras, /joint_states and /action.

    image: "jpeg", "png", "rgb8", "bgr8" or "mono8". gaps: [a, b) seconds with no message at all;
    camera_outage: [a, b) seconds with no camera frame. camera_latency: header stamps are that
    much older than the log time. rosbags closes an MCAP chunk every ~1 MiB: raw frames of
    120x160 give a bag of several chunks in a second or two.
    corrupt_frame: that frame's payload is not an image at all; flipped_frame: 32 bytes in the
    middle of that JPEG are inverted. action_until: /action stops then. service_events: a
    service's request/response events recorded as rosbag2 (Jazzy) records them. storage: "mcap"
    or "sqlite3"; compression: None, "storage" (zstd MCAP chunks), "file" or "message" (zstd).
    split_at: the bag is split into two files at that second, as `ros2 bag record -b` does.
    texture: fine noise on every frame (JPEG scaling then shows in the pixels).
    undecodable: topic -> which of its messages (0: its first; never that one) are recorded as
    bytes that do not deserialize.
    """
    events = _bag_events(duration, cameras, camera_hz, camera_offset, image, size, joints, joint_hz,
                         action_hz, action_type, camera_latency, gaps, camera_outage, corrupt_frame,
                         flipped_frame, action_until, extra_topic, texture)
    if undecodable:
        events = _undecodable(events, undecodable)
    if split_at is None:
        return _write_events(path, events, storage, compression, service_events)
    parts = [_write_events(path.parent / f".{path.name}-part{i}", part, storage, compression, service_events)
             for i, part in enumerate(([e for e in events if e[0] < at_ns(split_at)],
                                       [e for e in events if e[0] >= at_ns(split_at)]))]
    return _join_split(path, parts)


def _bag_events(duration, cameras, camera_hz, camera_offset, image, size, joints, joint_hz, action_hz,
                action_type, camera_latency, gaps, camera_outage, corrupt_frame, flipped_frame,
                action_until, extra_topic, texture) -> list:
    import cv2

    ts = _typestore()
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Compressed, Raw = T["sensor_msgs/msg/CompressedImage"], T["sensor_msgs/msg/Image"]
    JointState = T["sensor_msgs/msg/JointState"]
    Array, Layout = T["std_msgs/msg/Float64MultiArray"], T["std_msgs/msg/MultiArrayLayout"]

    def header(t_ns: int):
        return Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="")

    def silent(t: float, spans) -> bool:
        return any(a <= t < b for a, b in spans)

    events: list[tuple[int, str, object]] = []
    h, w = size
    k = 0
    for i in range(int(duration * camera_hz) + 1):
        t = camera_offset + i / camera_hz
        if t > duration or silent(t, gaps) or (camera_outage and silent(t, [camera_outage])):
            continue
        t_ns = at_ns(t)
        rgb = marked_image(h, w, frame_grey(k))
        if texture:
            noise = np.random.default_rng(k).integers(-40, 40, rgb.shape)
            rgb = np.clip(rgb.astype(int) + noise, 0, 255).astype(np.uint8)
        stamp = header(t_ns - int(camera_latency * 1e9))
        for topic in cameras:
            if image in ("jpeg", "png"):
                ok, buf = cv2.imencode(".jpg" if image == "jpeg" else ".png", rgb[:, :, ::-1],
                                       [cv2.IMWRITE_JPEG_QUALITY, 95] if image == "jpeg" else [])
                data = buf.ravel()
                if corrupt_frame == k:
                    data = np.frombuffer(b"this is not a jpeg at all", np.uint8)
                if flipped_frame == k:  # in the middle of the entropy-coded scan, past the headers
                    data = data.copy()
                    scan = int(np.flatnonzero((data[:-1] == 0xFF) & (data[1:] == 0xDA))[0])
                    middle = (scan + len(data)) // 2
                    data[middle:middle + 32] ^= 0xFF
                msg = Compressed(header=stamp, format=image, data=data)
            else:
                pixels = {"rgb8": rgb, "bgr8": rgb[:, :, ::-1], "mono8": rgb[:, :, :1]}[image]
                channels = pixels.shape[2]
                msg = Raw(header=stamp, height=h, width=w, encoding=image, is_bigendian=0,
                          step=w * channels, data=np.ascontiguousarray(pixels).ravel())
            events.append((t_ns, topic, msg))
        k += 1
    for i in range(int(duration * joint_hz) + 1):
        t = i / joint_hz
        if silent(t, gaps):
            continue
        t_ns = at_ns(t)
        index = np.array([int(j[1:]) for j in joints], dtype=np.float64)
        events.append((t_ns, "/joint_states", JointState(
            header=header(t_ns), name=list(joints), position=index + t, velocity=-index,
            effort=np.zeros(0))))
    for i in range(int(duration * action_hz) + 1):
        t = i / action_hz
        if silent(t, gaps) or (action_until is not None and t > action_until):
            continue
        t_ns = at_ns(t) + 1_000  # 1 us after the joints: a distinct time
        if action_type == "array":
            msg = Array(layout=Layout(dim=[], data_offset=0), data=np.array([t, i], np.float64))
        else:
            msg = JointState(header=header(t_ns), name=["g1", "g0"], position=np.array([t, -t]),
                             velocity=np.zeros(0), effort=np.zeros(0))
        events.append((t_ns, "/action", msg))
    if extra_topic:
        events.append((START_NS, "/diagnostics", Array(layout=Layout(dim=[], data_offset=0),
                                                      data=np.zeros(1))))
    events.sort(key=lambda e: e[0])
    return events


def _undecodable(events: list, which: dict[str, tuple[int, ...]]) -> list:
    counts: dict[str, int] = {}
    out = []
    for t_ns, topic, msg in events:
        k = counts[topic] = counts.get(topic, -1) + 1
        out.append((t_ns, topic, UNDECODABLE if k in which.get(topic, ()) else msg))
    return out


SERVICE_TOPIC = "/gripper/set_force/_service_event"
SERVICE_TYPE = "example_interfaces/srv/AddTwoInts_Event"
# rosbag2 (Jazzy) records a service event's definition as the .srv text, which rosbags cannot parse
SERVICE_DEFINITION = "int64 a\nint64 b\n---\nint64 sum\n"


def _write_events(path: Path, events: list, storage: str, compression: str | None,
                  service_events: bool) -> Path:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    ts = _typestore()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
    if compression:
        writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with writer:
        conns = {}
        for _, topic, msg in events:
            if topic not in conns and not isinstance(msg, bytes):
                conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
        for t_ns, topic, msg in events:
            data = msg if isinstance(msg, bytes) else ts.serialize_cdr(msg, msg.__msgtype__)
            writer.write(conns[topic], t_ns, data)
        if service_events:
            conn = writer.add_connection(SERVICE_TOPIC, SERVICE_TYPE, msgdef=SERVICE_DEFINITION,
                                         rihs01="RIHS01_" + "5" * 64)
            for i in range(3):  # opaque to arpctl: it never reads them
                writer.write(conn, START_NS + i * 100_000_000, bytes(48))
    return path


def _join_split(path: Path, parts: list[Path]) -> Path:
    """Two bags -> one split bag: <name>_0, <name>_1 files and one metadata.yaml listing both."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    path.mkdir(parents=True)
    metas, files = [], []
    for i, part in enumerate(parts):
        meta = yaml.load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (name,) = meta["relative_file_paths"]
        target = f"{path.name}_{i}{name[len(part.name):]}"
        (part / name).rename(path / target)
        for f in meta.get("files", []):
            f["path"] = target
        metas.append(meta)
        files.append(target)
        for leftover in part.iterdir():
            leftover.unlink()
        part.rmdir()
    joined = metas[0]
    joined["relative_file_paths"] = files
    joined["files"] = [f for m in metas for f in m.get("files", [])]
    joined["message_count"] = sum(m["message_count"] for m in metas)
    end = max(m["starting_time"]["nanoseconds_since_epoch"] + m["duration"]["nanoseconds"] for m in metas)
    joined["duration"]["nanoseconds"] = end - joined["starting_time"]["nanoseconds_since_epoch"]
    counts: dict[str, int] = {}
    for m in metas:
        for t in m["topics_with_message_count"]:
            counts[t["topic_metadata"]["name"]] = counts.get(t["topic_metadata"]["name"], 0) + t["message_count"]
    for t in joined["topics_with_message_count"]:
        t["message_count"] = counts[t["topic_metadata"]["name"]]
    with open(path / "metadata.yaml", "w") as f:
        yaml.dump({"rosbag2_bagfile_information": joined}, f)
    return path


def bag_files(bag: Path) -> list[Path]:
    return sorted(p for p in bag.iterdir() if p.name != "metadata.yaml")


def mcap_file(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def truncate(path: Path, keep_fraction: float) -> int:
    """Cut a file as a crash mid-recording would; returns the new size."""
    size = int(path.stat().st_size * keep_fraction)
    with open(path, "r+b") as f:
        f.truncate(size)
    return size


RECIPE = """
fps = {fps}
task = "pick up the cube"
time_base = "{time_base}"
on_stale = "{on_stale}"
{extra}

[cameras.image]
topic = "/cam/front"
resize = [24, 32]

[state]
topic = "/joint_states"
{state_extra}

[action]
topic = "/action"
"""


def write_recipe(path: Path, *, fps: float = 10, time_base: str = "log", on_stale: str = "drop",
                 extra: str = "", state_extra: str = "") -> Path:
    path.write_text(RECIPE.format(fps=fps, time_base=time_base, on_stale=on_stale, extra=extra,
                                  state_extra=state_extra))
    return path
