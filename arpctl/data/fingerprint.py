"""A dataset's identity: a hash of its meta JSON files and its parquet files (names, sizes, contents).

A run stores the fingerprint of the dataset it was trained on, so `--resume`, `--stage policy`
and `--tokenizer-from` can refuse other data of the same shape. Videos are left out (they are
large, and their content is summarised by meta/stats.json and meta/episodes); the data parquet is
small, low-dimensional columns only.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

CHUNK = 1 << 20


def dataset_files(root: Path) -> list[Path]:
    root = Path(root)
    found = set(root.glob("meta/*.json")) | set(root.glob("meta/**/*.parquet")) | set(root.glob("data/**/*.parquet"))
    return sorted(p for p in found if p.is_file())


def dataset_fingerprint(root: str | os.PathLike) -> str:
    """"sha256:<32 hex>" over each file's relative name, size and content hash."""
    root = Path(root)
    total = hashlib.sha256()
    for path in dataset_files(root):
        content = hashlib.sha256()
        with open(path, "rb") as f:
            while block := f.read(CHUNK):
                content.update(block)
        total.update(f"{path.relative_to(root).as_posix()}\0{path.stat().st_size}\0{content.hexdigest()}\n".encode())
    return "sha256:" + total.hexdigest()[:32]
