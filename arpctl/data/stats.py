"""Feature statistics in LeRobot's stats.json form: min, max, mean, std, count, q01..q99.

Vectors: per dimension. Images: per channel, on [0, 1], shaped (3, 1, 1) as LeRobot stores them.
"""

from __future__ import annotations

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count") + QUANTILE_KEYS


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """`values (N, d)` or `(N,)` -> each stat `(d,)` (`(1,)` for scalars); count `(1,)`."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(len(x), -1)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    for key, value in zip(QUANTILE_KEYS, np.quantile(x, QUANTILES, axis=0)):
        stats[key] = value
    return stats


class ImageStats:
    """Per-channel statistics of uint8 frames from a 256-bin histogram: exact and streaming."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def update(self, frames: np.ndarray) -> None:
        """`frames (T, h, w, 3) uint8`."""
        flat = frames.reshape(-1, 3)
        for c in range(3):
            self.hist[c] += np.bincount(flat[:, c], minlength=256)
        self.frames += len(frames)

    def merge(self, other: "ImageStats") -> None:
        self.hist += other.hist
        self.frames += other.frames

    def result(self) -> dict[str, np.ndarray]:
        levels = np.arange(256, dtype=np.float64) / 255.0
        total = self.hist.sum(axis=1, keepdims=True).astype(np.float64)
        p = self.hist / total
        mean = (p * levels).sum(axis=1)
        std = np.sqrt(np.maximum((p * levels**2).sum(axis=1) - mean**2, 0.0))
        cdf = np.cumsum(p, axis=1)
        present = self.hist > 0
        stats = {
            "min": levels[present.argmax(axis=1)],
            "max": levels[255 - present[:, ::-1].argmax(axis=1)],
            "mean": mean,
            "std": std,
        }
        shaped = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
        shaped["count"] = np.array([self.frames], dtype=np.int64)
        for key, q in zip(QUANTILE_KEYS, QUANTILES):
            shaped[key] = levels[(cdf >= q - 1e-12).argmax(axis=1)].reshape(3, 1, 1)
        return shaped


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {feature: {k: np.asarray(v).tolist() for k, v in s.items()} for feature, s in stats.items()}


def from_json(obj: dict) -> dict[str, dict[str, np.ndarray]]:
    return {feature: {k: np.asarray(v) for k, v in s.items()} for feature, s in obj.items()}
