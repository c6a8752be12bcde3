"""A dataset's identity: a hash of its meta JSON files and its parquet files (names, sizes, contents).

A run stores the fingerprint of the dataset it was trained on, so `--resume`, `--stage policy`
and `--tokenizer-from` can refuse other data of the same shape. Videos are left out (they are
large, and their content is summarised by meta/stats.json and meta/episodes); the data parquet is
small, low-dimensional columns only.

When the dataset was written (its provenance's `created`) is left out too: the same demos collected
again are the same dataset (every other file is byte-identical), so a tokenizer trained on one copy
can be reused on another. Runs written before hashed that time as well; `dataset_fingerprints` also
returns that older fingerprint, and a check accepts either.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from arpctl.util.outpath import DATASET

CHUNK = 1 << 20
PROVENANCE = DATASET.marker  # meta/arpctl_provenance.json
WRITE_TIME = "created"  # the one provenance field that differs between two writes of the same data


def dataset_files(root: Path) -> list[Path]:
    root = Path(root)
    found = set(root.glob("meta/*.json")) | set(root.glob("meta/**/*.parquet")) | set(root.glob("data/**/*.parquet"))
    return sorted(p for p in found if p.is_file())


def _file_hash(path: Path) -> str:
    content = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK):
            content.update(block)
    return content.hexdigest()


def _timeless(raw: bytes) -> bytes | None:
    """The provenance without its write time, canonically encoded; None when it has no such field."""
    try:
        doc = json.loads(raw)
    except ValueError:
        return None
    if not isinstance(doc, dict) or WRITE_TIME not in doc:
        return None
    return json.dumps({k: v for k, v in doc.items() if k != WRITE_TIME}, sort_keys=True).encode()


def dataset_fingerprints(root: str | os.PathLike) -> tuple[str, str]:
    """("sha256:<32 hex>" without the write time, the same with it, as runs before stored it):
    over each file's relative name, size and content hash."""
    root = Path(root)
    current, legacy = hashlib.sha256(), hashlib.sha256()
    for path in dataset_files(root):
        name = path.relative_to(root).as_posix()
        provenance = path.read_bytes() if name == PROVENANCE else None  # small: read once, hashed twice
        digest = _file_hash(path) if provenance is None else hashlib.sha256(provenance).hexdigest()
        line = f"{name}\0{path.stat().st_size}\0{digest}\n".encode()
        legacy.update(line)
        timeless = _timeless(provenance) if provenance is not None else None
        if timeless is not None:
            line = f"{name}\0timeless\0{hashlib.sha256(timeless).hexdigest()}\n".encode()
        current.update(line)
    return "sha256:" + current.hexdigest()[:32], "sha256:" + legacy.hexdigest()[:32]


def dataset_fingerprint(root: str | os.PathLike) -> str:
    """The fingerprint a run stores for its dataset (`dataset_fingerprints`' first)."""
    return dataset_fingerprints(root)[0]
