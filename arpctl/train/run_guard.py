"""Who may write a run folder, and on which data.

- One writer at a time: `arpctl train` holds an flock on RUN/.lock from start to end.
- `--force` replaces only an arpctl run, and only once every check has passed.
- `--resume`, `--stage policy` on top of a tokenizer and `--tokenizer-from` refuse another
  dataset: the run stores its dataset's fingerprint (data/fingerprint.py).
- What a killed write left inside the run (hidden temp folders and files, a stage checkpoint
  parked mid-swap) is cleaned, or put back, when the next writer takes the lock.
- A fresh run that fails before its first checkpoint leaves no run folder behind.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from arpctl.util.errors import ArpctlError
from arpctl.util.fsutil import clean_interrupted, try_lock
from arpctl.util.outpath import check_writable

log = logging.getLogger("arpctl")

LOCK = ".lock"
FINGERPRINT = "dataset_fingerprint"   # the key in config.json
STAGE_FOLDERS = ("tokenizer", "policy")
COPY = ".tokenizer.copy"              # --tokenizer-from copies here, then renames
ATOMIC_FILES = ("config.json", "metrics.jsonl", "eval.jsonl", "curves.png")  # atomic_write_bytes' `.NAME.*`


def holds_run_files(run_dir: Path) -> bool:
    """Anything in the folder but the lock file."""
    return Path(run_dir).is_dir() and any(p.name != LOCK for p in Path(run_dir).iterdir())


def has_checkpoint(run_dir: Path) -> bool:
    return any((Path(run_dir) / stage / "state.json").is_file() for stage in STAGE_FOLDERS)


class RunFolder:
    """`with RunFolder(run_dir) as folder:` the run folder, created if needed, locked, cleaned up.

    Set `folder.fresh = True` once this process starts the run from nothing: if the block then
    fails before a stage checkpoint exists, the folder is removed again (or emptied, if it was
    there before).
    """

    def __init__(self, run_dir: str | os.PathLike):
        self.dir = Path(run_dir)
        self.fd: int | None = None
        self.created = False
        self.fresh = False

    @classmethod
    def tidy(cls, run_dir: str | os.PathLike) -> None:
        """Clean up after a killed writer before the run is even looked at (a no-op while one writes)."""
        run_dir = Path(run_dir)
        if not (run_dir / "config.json").is_file():
            return  # not a run: nothing of ours to tidy
        fd = try_lock(run_dir / LOCK)
        if fd is not None:
            try:
                cls(run_dir).clean_leftovers()
            finally:
                os.close(fd)

    def __enter__(self) -> "RunFolder":
        check_writable(self.dir)
        self.created = not self.dir.exists()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fd = try_lock(self.dir / LOCK)
        if self.fd is None:
            raise ArpctlError(f"{self.dir}: another arpctl process is training this run "
                              f"(it holds {self.dir / LOCK}); wait for it, or use another --out")
        try:
            self.clean_leftovers()
        except BaseException:
            os.close(self.fd)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is not None and self.fresh and not has_checkpoint(self.dir):
                if self.created:
                    shutil.rmtree(self.dir, ignore_errors=True)
                else:
                    self.empty(keep_lock=False)
        finally:
            os.close(self.fd)

    def clean_leftovers(self) -> None:
        """Remove what an interrupted writer left (we hold the lock: nobody else writes here)."""
        for stage in STAGE_FOLDERS:
            clean_interrupted(self.dir / stage)
        if (self.dir / COPY).exists():
            shutil.rmtree(self.dir / COPY, ignore_errors=True)
            log.info("%s: removed %s, left by an interrupted --tokenizer-from copy", self.dir, COPY)
        for name in ATOMIC_FILES:
            for leftover in self.dir.glob(f".{name}.*"):
                leftover.unlink(missing_ok=True)
                log.info("%s: removed %s, left by an interrupted write", self.dir, leftover.name)

    def empty(self, keep_lock: bool = True) -> None:
        """Delete everything in the run folder (for --force), keeping the lock we hold."""
        for entry in self.dir.iterdir():
            if entry.name == LOCK and keep_lock:
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()


def check_same_dataset(run_dir: Path, doc: dict, fingerprints: tuple[str, ...], dataset: str, why: str) -> None:
    """The run (its config.json document `doc`) must have been trained on this dataset: the fingerprint
    it stored is one of the dataset's (data/fingerprint.py: today's, or the one older runs stored)."""
    saved = doc.get(FINGERPRINT)
    if saved is None:
        log.warning("%s: recorded no dataset fingerprint (made by arpctl %s); cannot check that %s is its dataset",
                    run_dir, doc.get("arpctl_version", "?"), dataset)
        return
    if saved not in fingerprints:
        raise ArpctlError(f"{dataset}: not the dataset {run_dir} was trained on ({why}: its files differ from "
                          f"the ones fingerprinted in {run_dir / 'config.json'}); use that dataset, or another --out")
