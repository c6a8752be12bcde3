"""ROS 2 message contents -> arrays: JointState and MultiArray vectors, camera frames.

Camera frames are decoded at a scale picked from each image's own header (libjpeg-turbo decodes
JPEG at M/8 of full size for much less work), so the same message always gives the same pixels,
whatever thread decodes it and in whatever order. A JPEG that libjpeg-turbo flags (bad Huffman
codes, a premature end, stray bytes) is a `CorruptImage`; JPEG has no checksum, so damage that
still decodes cleanly cannot be seen.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from arpctl.sources.recipe import CameraSpec
from arpctl.util.errors import DataError

RAW_ENCODINGS = ("rgb8", "bgr8", "mono8")


class CorruptImage(DataError):
    """A camera message whose image does not decode."""


def as_u8(data: Any) -> np.ndarray:
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8)


def stamp_ns(msg: Any) -> int | None:
    header = getattr(msg, "header", None)
    if header is None:
        return None
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def at(bag: Path, topic: str, t_ns: int) -> str:
    return f"{bag}: {topic} at t={t_ns / 1e9:.6f} s"


class JointVector:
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
                    raise DataError(f"{at(self.bag, self.topic, t_ns)}: joint {joint!r} missing "
                                    f"(the message has: {', '.join(names) or 'no joints'})")
            perm = self._perm[names] = np.array([index[j] for j in self.joints], dtype=np.int64)
        parts = []
        for name in self.fields:
            values = np.asarray(getattr(msg, name), dtype=np.float64)
            if values.shape != (len(names),):
                raise DataError(f"{at(self.bag, self.topic, t_ns)}: {name} has {values.size} values "
                                f"for {len(names)} joints")
            parts.append(values[perm])
        return np.concatenate(parts)


class ArrayVector:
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
                raise DataError(f"{at(self.bag, self.topic, t_ns)}: {self.dim} values but the recipe "
                                f"names {len(self._names)}")
        if values.size != self.dim:
            raise DataError(f"{at(self.bag, self.topic, t_ns)}: {values.size} values, "
                            f"expected {self.dim} as in the first message")
        return values


class Frame:
    """An Image or CompressedImage message -> (height, width, 3) uint8 RGB at the recipe's size."""

    def __init__(self, bag: Path, spec: CameraSpec):
        self.bag, self.spec = bag, spec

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
        buf = as_u8(msg.data)
        kind = (msg.format or "compressed").split(";")[0].strip() or "compressed"
        if buf[:2].tobytes() == b"\xff\xd8":  # a JPEG, whatever the format string says
            import simplejpeg

            h, w = self.spec.resize
            try:
                # the smallest M/8 scale still at least the stored size; strict: warnings are errors
                return simplejpeg.decode_jpeg(buf, colorspace="RGB", min_height=h, min_width=w, strict=True)
            except ValueError as err:
                raise CorruptImage(f"{at(self.bag, self.spec.topic, t_ns)}: corrupt {kind} image ({err})") from None
        image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if image is None:  # cv2 signals corrupt data by None, not by raising
            raise CorruptImage(f"{at(self.bag, self.spec.topic, t_ns)}: corrupt {kind} image (cv2.imdecode failed)")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def _raw(self, cv2, msg: Any, t_ns: int) -> np.ndarray:
        if msg.encoding not in RAW_ENCODINGS:
            raise DataError(f"{at(self.bag, self.spec.topic, t_ns)}: image encoding {msg.encoding!r} "
                            f"not supported (expected one of: {', '.join(RAW_ENCODINGS)})")
        channels = 1 if msg.encoding == "mono8" else 3
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = as_u8(msg.data)
        if step < w * channels or data.size < h * step:
            raise CorruptImage(f"{at(self.bag, self.spec.topic, t_ns)}: image data holds {data.size} bytes, "
                            f"expected {h}x{step} for {w}x{h} {msg.encoding}")
        image = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
        if msg.encoding == "bgr8":
            return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        if msg.encoding == "mono8":
            return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        return np.ascontiguousarray(image)
