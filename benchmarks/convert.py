"""MCAP conversion speed against its floor, and its peak memory, as JSON.

Writes a synthetic teleop bag with the rosbags writer (two 480x640 JPEG cameras at 30 Hz, joint
states and actions at 200 Hz; --minutes long, 1 by default, 10 s with --quick) into a temporary
folder, then times
(a) the floor: reading, deserializing and cv2.imdecode of every frame at full size, one thread, and
(b) the full `arpctl convert mcap` to a 30 fps, 128x128 LeRobot dataset (video encoding included),
    in a child process whose peak resident memory is reported,
and, for the breakdown (unless --no-breakdown), the MCAP source alone (no writing). The goal:
(b) within 1.2x (a), and a peak memory that does not grow with the length (under 2 GB for 60 min).

  python benchmarks/convert.py [--quick | --minutes M] [--no-breakdown] [--no-floor] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import heapq
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from arpctl.util.fsutil import atomic_write_json

CAMERAS = ("/camera/front/image_raw/compressed", "/camera/wrist/image_raw/compressed")
RECIPE = f"""
fps = 30
task = "benchmark teleop"
[cameras.image]
topic = "{CAMERAS[0]}"
resize = [128, 128]
[cameras.wrist_image]
topic = "{CAMERAS[1]}"
resize = [128, 128]
[state]
topic = "/joint_states"
[action]
topic = "/teleop/action"
"""


def camera_frames(count: int, seed: int) -> list[np.ndarray]:
    """JPEG buffers of camera-like content (smooth texture, a moving object, sensor noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    texture = cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (640, 480),
                         interpolation=cv2.INTER_CUBIC)
    frames = []
    for i in range(count):
        image = texture.copy()
        x = 50 + (i * 13) % 500
        cv2.rectangle(image, (x, 200), (x + 90, 300), (30, 30, 200), -1)
        image = cv2.add(image, rng.integers(0, 12, image.shape, dtype=np.uint8))
        frames.append(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].ravel())
    return frames


def write_bag(path: Path, seconds: float) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Image, Joints = T["sensor_msgs/msg/CompressedImage"], T["sensor_msgs/msg/JointState"]
    Array, Layout = T["std_msgs/msg/Float64MultiArray"], T["std_msgs/msg/MultiArrayLayout"]
    start = 1_700_000_000 * 10**9
    pools = [camera_frames(30, seed) for seed in range(len(CAMERAS))]  # distinct frames, cycled
    joints = [f"joint_{i}" for i in range(7)]

    def header(t):
        return Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="")

    def stream(period_ns: int, offset_ns: int, count: int, topic: str, kind: str, c: int = 0):
        return ((start + i * period_ns + offset_ns, topic, kind, i, c) for i in range(count))

    # every stream is periodic: merge them lazily, so an hour-long bag is never held in memory
    streams = [stream(33_333_333, c * 2_000_000, int(seconds * 30), topic, "image", c)
               for c, topic in enumerate(CAMERAS)]
    streams += [stream(5_000_000, 0, int(seconds * 200), "/joint_states", "joints"),
                stream(5_000_000, 1_000, int(seconds * 200), "/teleop/action", "action")]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {topic: writer.add_connection(topic, Image.__msgtype__, typestore=ts) for topic in CAMERAS}
        conns["/joint_states"] = writer.add_connection("/joint_states", Joints.__msgtype__, typestore=ts)
        conns["/teleop/action"] = writer.add_connection("/teleop/action", Array.__msgtype__, typestore=ts)
        for t, topic, kind, i, c in heapq.merge(*streams):
            if kind == "image":
                msg = Image(header=header(t), format="jpeg", data=pools[c][i % 30])
            elif kind == "joints":
                msg = Joints(header=header(t), name=joints, position=np.sin(i / 200 + np.arange(7)),
                             velocity=np.zeros(7), effort=np.zeros(0))
            else:
                msg = Array(layout=Layout(dim=[], data_offset=0), data=np.cos(i / 200 + np.arange(7)))
            writer.write(conns[topic], t, ts.serialize_cdr(msg, msg.__msgtype__))


def floor(path: Path) -> dict:
    """Read + deserialize every message + decode every frame at full size."""
    import cv2
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    t0 = time.perf_counter()
    frames = messages = 0
    read_s = 0.0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            messages += 1
            if conn.topic in CAMERAS:
                t1 = time.perf_counter()
                if cv2.imdecode(msg.data, cv2.IMREAD_COLOR) is None:
                    raise RuntimeError("benchmark frame failed to decode")
                read_s -= time.perf_counter() - t1
                frames += 1
    total = time.perf_counter() - t0
    return {"seconds": total, "read_deserialize_s": total + read_s, "frames": frames, "messages": messages}


def source_only(path: Path) -> float:
    """The MCAP source alone (read, resample, decode the picked frames), without writing."""
    import tomllib

    from arpctl.sources.mcap import McapSource, find_bags
    from arpctl.sources.recipe import parse_recipe

    t0 = time.perf_counter()
    for _ in McapSource(find_bags([path]), parse_recipe(tomllib.loads(RECIPE))):
        pass
    return time.perf_counter() - t0


def convert(path: Path, work: Path) -> dict:
    """`arpctl convert mcap` in a child process: its time (from the call, past the interpreter's start)
    and the child's peak resident memory."""
    recipe = work / "recipe.toml"
    recipe.write_text(RECIPE)
    out, timing = work / "dataset", work / "timing.json"
    argv = ["convert", "mcap", str(path), "--recipe", str(recipe), "--out", str(out), "--force"]
    # the child's stdout goes to our stderr: stdout carries this benchmark's JSON alone
    done = subprocess.run([sys.executable, __file__, "--child", str(timing), *argv], stdout=sys.stderr)
    if done.returncode != 0:
        raise RuntimeError(f"conversion failed with exit code {done.returncode}")
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB on Linux
    info = json.loads((out / "meta" / "info.json").read_text())
    return {"seconds": json.loads(timing.read_text())["seconds"], "peak_rss_mb": round(peak_mb, 1),
            "frames": info["total_frames"], "episodes": info["total_episodes"]}


def child(timing: Path, argv: list[str]) -> None:
    from arpctl.cli import main as arpctl

    t0 = time.perf_counter()
    code = arpctl(argv)
    timing.write_text(json.dumps({"seconds": time.perf_counter() - t0}))
    sys.exit(code)


def main() -> None:
    if sys.argv[1:2] == ["--child"]:
        child(Path(sys.argv[2]), sys.argv[3:])
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="a 10 s bag")
    parser.add_argument("--minutes", type=float, default=1.0, help="the bag's length (default 1)")
    parser.add_argument("--no-breakdown", action="store_true", help="skip timing the source alone")
    parser.add_argument("--no-floor", action="store_true",
                        help="skip the floor (no ratio): the conversion's time and peak memory only")
    parser.add_argument("--out", type=Path, help="write the JSON here instead of stdout")
    args = parser.parse_args()
    seconds = 10.0 if args.quick else args.minutes * 60
    work = Path(tempfile.mkdtemp(prefix="arpctl-bench-convert-"))
    try:
        bag = work / "teleop"
        t0 = time.perf_counter()
        write_bag(bag, seconds)
        write_s = time.perf_counter() - t0
        bag_bytes = sum(p.stat().st_size for p in bag.iterdir())
        floor_result = None if args.no_floor else floor(bag)
        convert_result = convert(bag, work)
        if not args.no_breakdown:
            convert_result["source_only_s"] = source_only(bag)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    report = {
        "bag": {"seconds": seconds, "bytes": bag_bytes, "cameras": "2x 480x640 JPEG @30 Hz",
                "joints_actions_hz": 200, "write_s": round(write_s, 2)},
        "floor": floor_result and {**floor_result, "frames_per_s": floor_result["frames"] / floor_result["seconds"]},
        "convert": {**convert_result, "dataset": "30 fps, 2 cameras 128x128"},
        "ratio": floor_result and convert_result["seconds"] / floor_result["seconds"],
        "goal_ratio": 1.2,
        "goal_peak_rss_mb": 2048,
    }
    report["meets_goal"] = ((report["ratio"] is None or report["ratio"] <= report["goal_ratio"])
                            and convert_result["peak_rss_mb"] <= report["goal_peak_rss_mb"])
    if args.out:
        atomic_write_json(args.out, report)
    else:
        print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
