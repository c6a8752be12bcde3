"""Field checks for a dataset's meta files: one DataError naming the file and the field.

A hand-edited or half-copied dataset should fail where it is read, in one line, not as a
KeyError deep in training or as NaN weights after an hour.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from arpctl.data.episode import ACTION, STATE
from arpctl.data.stats import from_json
from arpctl.util.errors import DataError
from arpctl.util.fieldtypes import fits
from arpctl.util.fsutil import read_json


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def check_info(info, path: Path) -> None:
    """meta/info.json: fps a number > 0, counts integers >= 0, every feature a dtype and a shape.

    (The reader then checks the shapes of the features it uses.)"""
    if not isinstance(info, dict):
        raise DataError(f"{path}: expected a JSON object")
    fps = info.get("fps")
    if not (_is_number(fps) and math.isfinite(fps) and fps > 0):
        raise DataError(f"{path}: field 'fps': expected a number > 0, got {_short(fps)}")
    for key in ("total_episodes", "total_frames"):
        value = info.get(key)
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
            raise DataError(f"{path}: field '{key}': expected an integer >= 0, got {value!r}")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DataError(f"{path}: 'features' is not a table of features")
    for name, feature in features.items():
        if not isinstance(feature, dict) or not isinstance(feature.get("shape"), list):
            raise DataError(f"{path}: feature '{name}' has no shape")
        shape = feature["shape"]
        if not (fits(shape, list[int]) and all(n >= 0 for n in shape)):
            raise DataError(f"{path}: feature '{name}' has shape {_short(shape)}, expected a list of sizes")
        if not isinstance(feature.get("dtype"), str):
            raise DataError(f"{path}: feature '{name}' has no dtype")


# the statistics training reads (normalisation), per feature
NEEDED_STATS = {ACTION: ("min", "max"), STATE: ("mean", "std")}


def read_stats(root: Path, dims: dict[str, int]) -> dict[str, dict[str, np.ndarray]]:
    """meta/stats.json as arrays; the statistics of `dims`' features (name -> size) must be there, finite."""
    path = Path(root) / "meta" / "stats.json"
    if not path.is_file():
        raise DataError(f"{path}: missing (the dataset's feature statistics)")
    doc = read_json(path)
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise DataError(f"{path}: expected an object of features, each an object of statistics")
    for feature, size in dims.items():
        if size == 0:
            continue
        for stat in NEEDED_STATS.get(feature, ()):
            value = doc.get(feature, {}).get(stat)
            try:
                array = np.asarray(value, dtype=np.float64).ravel()
            except (TypeError, ValueError):
                array = np.zeros(0)
            if value is None:
                raise DataError(f"{path}: {feature}.{stat} missing")
            if array.size != size or not np.isfinite(array).all():
                raise DataError(f"{path}: {feature}.{stat}: expected {size} finite numbers, got {_short(value)}")
    try:
        return from_json(doc)
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: not numeric statistics ({err})") from None
