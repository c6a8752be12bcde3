"""Where a command may write: never onto its own inputs, and `--force` replaces only arpctl's outputs.

Every command that takes `--out` calls `guard_output` before any work, so a refusal costs nothing:
- `--out` may not be, contain or sit inside an input (exit 2), with or without `--force`;
- an existing `--out` is replaced only with `--force`, and only when arpctl wrote it (exit 1);
- the place must be writable: no file on the way, no read-only folder (exit 1).
The final rename re-checks the target (fsutil.atomic_dir), so what appears meanwhile is kept.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from arpctl.util.errors import ArpctlError, UsageError


@dataclass(frozen=True)
class OutputKind:
    """What a command writes, and the file that shows arpctl wrote one (with these JSON keys)."""

    name: str
    marker: str
    keys: tuple[str, ...]

    def written_by_arpctl(self, path: Path) -> bool:
        try:
            doc = json.loads((Path(path) / self.marker).read_text())
        except (OSError, ValueError):
            return False
        return isinstance(doc, dict) and all(key in doc for key in self.keys)


DATASET = OutputKind("dataset", "meta/arpctl_provenance.json", ("arpctl_version",))
RUN = OutputKind("run", "config.json", ("arpctl_version", "config"))
ABLATION = OutputKind("ablation", "ablation.json", ("table", "columns"))


def is_free(path: Path) -> bool:
    """Nothing there, or an empty folder (which a rename may replace)."""
    path = Path(path)
    if not os.path.lexists(path):
        return True
    return path.is_dir() and not path.is_symlink() and not any(path.iterdir())


def check_not_an_input(out: Path, inputs: Iterable[str | os.PathLike | None], option: str = "--out") -> None:
    """`out` may not be an input, hold one, or lie inside one: --force would delete it, or write into it."""
    mine = Path(out).resolve()
    for given in inputs:
        if given is None:
            continue
        other = Path(given).resolve()
        if mine == other:
            raise UsageError(f"{option} {out}: is the input {given}; write somewhere else")
        if other in mine.parents:
            raise UsageError(f"{option} {out}: lies inside the input {given}; write somewhere else")
        if mine in other.parents:
            raise UsageError(f"{option} {out}: contains the input {given}; write somewhere else")


def check_writable(out: Path) -> None:
    """The nearest existing folder on the way to `out` must be a writable folder; `out` itself one or free."""
    out = Path(out)
    if os.path.lexists(out) and not out.is_dir():
        raise ArpctlError(f"{out}: exists and is not a folder")
    existing = out if out.exists() else out.parent
    while not os.path.lexists(existing) and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ArpctlError(f"{out}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ArpctlError(f"{out}: {existing} is not writable")


def check_replaceable(out: Path, force: bool, kind: OutputKind | None) -> bool:
    """True when `out` exists and --force may replace it; raises when it exists and may not.

    kind None: anything arpctl keeps inside its own folders (a checkpoint) may be replaced.
    """
    out = Path(out)
    if is_free(out):
        return False
    if not force:
        raise ArpctlError(f"{out}: already exists (use --force to replace it)")
    if kind is not None and (not out.is_dir() or out.is_symlink() or not kind.written_by_arpctl(out)):
        raise ArpctlError(f"{out}: exists and is not an arpctl {kind.name} (no {kind.marker}); "
                          f"--force replaces only what arpctl wrote")
    return True


def guard_output(out: str | os.PathLike, kind: OutputKind, force: bool = False,
                 inputs: Iterable[str | os.PathLike | None] = (), option: str = "--out") -> None:
    """Every check that can refuse `--out` before any work (see the module docstring)."""
    out = Path(out)
    check_not_an_input(out, inputs, option)
    check_writable(out)
    check_replaceable(out, force, kind)
