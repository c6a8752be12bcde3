"""MP4 (H.264) writing and whole-file decoding with PyAV.

Frame n is presented at n / fps (constant frame rate), so a decoded frame maps back to its row
by its timestamp, as LeRobot's own decoder does.
"""

from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path
from typing import Callable

import numpy as np

from arpctl.util.errors import DataError

# Dataset frames are stored losslessly: H.264 in RGB (libx264rgb, qp 0, High 4:4:4 Predictive). A
# 4:2:0 encode at crf 20 turned reach's 1-2 pixel red goal at 64 px into grey, so training frames
# lacked what the policy sees at evaluation. lerobot 0.6.1 decodes this exactly (torchcodec and pyav).
# Preset ultrafast (CAVLC, the least analysis): against veryfast, 3-5x faster to encode and 1.5-2x
# to decode, for files ~30% larger (Meta-World 64 px: 4.1 against 3.2 KB a frame; measured).
# Rollout videos are for people: ordinary 4:2:0 H.264, a tenth of the size.
LOSSLESS = {"codec": "libx264rgb", "pix_fmt": "rgb24", "stored_pix_fmt": "gbrp",
            "options": {"qp": "0", "g": "2", "preset": "ultrafast", "bf": "0"}}
# Small GOP: random access (LeRobot decodes a few frames per sample) stays cheap.
VIEWING = {"codec": "libx264", "pix_fmt": "yuv420p", "stored_pix_fmt": "yuv420p",
           "options": {"crf": "20", "g": "2", "preset": "veryfast", "bf": "0"}}


def _rate(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1001)


class VideoWriter:
    """Append RGB frames to one mp4; `close()` returns LeRobot's `info` block for the feature.

    Each `write` is encoded in a background thread (libx264 releases the GIL), so it overlaps what
    the caller does next, such as reading and decoding the next part of a bag; one part at most is
    in flight, so memory grows by one part. The caller must not change an array after writing it.
    """

    def __init__(self, path: str | os.PathLike, fps: float, width: int, height: int, lossless: bool = True):
        import av  # heavy; only when writing

        self.encoding = LOSSLESS if lossless else VIEWING
        if not lossless and (width % 2 or height % 2):
            raise DataError(f"{path}: image size {height}x{width} must be even for 4:2:0 video")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps, self.width, self.height = fps, width, height
        self.frames = 0
        self._av = av
        self._container = av.open(str(self.path), mode="w")
        self._stream = self._container.add_stream(self.encoding["codec"], rate=_rate(fps),
                                                  options=self.encoding["options"])
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = self.encoding["pix_fmt"]
        self._encoder = ThreadPoolExecutor(1, thread_name_prefix="arpctl-encode")
        self._in_flight: Future | None = None

    def write(self, frames: np.ndarray) -> None:
        """`frames (T, height, width, 3) uint8`; an error from encoding the previous part is raised here."""
        self.flush()
        self.frames += len(frames)
        self._in_flight = self._encoder.submit(self._encode, frames)

    def flush(self) -> None:
        """Wait until every frame written so far is encoded (raising what encoding raised)."""
        in_flight, self._in_flight = self._in_flight, None
        if in_flight is not None:
            in_flight.result()

    def size_bytes(self) -> int:
        """The file's size once what is written so far is encoded: the same whatever the thread timing."""
        self.flush()
        return self.path.stat().st_size

    def _encode(self, frames: np.ndarray) -> None:
        for image in frames:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            for packet in self._stream.encode(frame):
                self._container.mux(packet)

    def close(self) -> dict:
        self.flush()
        self._encoder.shutdown()
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        return {
            "video.height": self.height,
            "video.width": self.width,
            "video.codec": "h264",
            "video.pix_fmt": self.encoding["stored_pix_fmt"],
            "video.is_depth_map": False,
            "video.fps": self.fps,
            "video.channels": 3,
            "has_audio": False,
        }

    def abort(self) -> None:
        try:
            self.flush()
        except Exception:  # noqa: BLE001 - already failing; the folder is removed anyway
            pass
        self._encoder.shutdown()
        try:
            self._container.close()
        except Exception:  # noqa: BLE001 - already failing; the folder is removed anyway
            pass


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float) -> Path:
    """One mp4 of `frames (T, h, w, 3) uint8` (e.g. a rollout), written to a temporary name first.

    Odd sizes are padded by one edge pixel (4:2:0 video needs even sizes).
    """
    path = Path(path)
    frames = np.asarray(frames, dtype=np.uint8)
    h, w = frames.shape[1:3]
    if h % 2 or w % 2:
        frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    writer = VideoWriter(tmp, fps, width=frames.shape[2], height=frames.shape[1], lossless=False)
    try:
        writer.write(frames)
        writer.close()
        os.replace(tmp, path)
    except BaseException:
        writer.abort()
        tmp.unlink(missing_ok=True)
        raise
    return path


def decode_video(path: str | os.PathLike, fps: float,
                 place: Callable[[float, np.ndarray], None]) -> int:
    """Decode every frame of `path` in order, calling `place(timestamp_s, rgb (h, w, 3))`.

    Returns the number of frames decoded.
    """
    import av

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: video file missing")
    count = 0
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else count / fps
                place(t, frame.to_ndarray(format="rgb24"))
                count += 1
    except av.error.FFmpegError as err:
        raise DataError(f"{path}: cannot decode video ({err})") from None
    return count
