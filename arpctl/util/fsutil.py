"""Writing outputs so that nothing half-written ever looks complete, and nothing is replaced by surprise."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

from arpctl.util.errors import ArpctlError
from arpctl.util.outpath import OutputKind, check_replaceable

log = logging.getLogger("arpctl")

WORK_TAG = ".tmp-"    # `.<out>.tmp-XXXX`: a write in progress, locked by its writer while it lives
LEGACY_TAG = ".old-"  # `.<out>.old-PID`: the previous output, parked by arpctl before 0.2 during a swap


def try_lock(path: Path, directory: bool = False) -> int | None:
    """An exclusive flock on a file (created if missing) or on an existing folder; None when another
    process holds it, or when the folder is gone (another process cleaned it up first).

    The lock lasts until the returned descriptor is closed, or the process dies. The caller says which
    kind `path` is: guessing from the disk could create a file where a folder just vanished.
    """
    flags = os.O_RDONLY | (os.O_DIRECTORY if directory else os.O_CREAT)
    try:
        fd = os.open(path, flags, 0o666)
    except FileNotFoundError:
        if directory:
            return None
        raise
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def clean_interrupted(out: str | os.PathLike) -> None:
    """Remove what a killed write to `out` left beside it; if it died mid-swap, put the old `out` back.

    A write in progress holds a lock on its folder, so only dead writers' folders are touched.
    """
    out = Path(out)
    if not out.parent.is_dir():
        return
    for leftover in sorted(out.parent.glob(f".{glob.escape(out.name)}{WORK_TAG}*")):
        fd = try_lock(leftover, directory=True) if leftover.is_dir() else None
        if fd is None:
            continue
        try:
            _finish_leftover(out, leftover, leftover / "old")
        finally:
            os.close(fd)
    for leftover in sorted(out.parent.glob(f".{glob.escape(out.name)}{LEGACY_TAG}*")):
        pid = leftover.name.rsplit("-", 1)[-1]
        if leftover.is_dir() and pid.isdigit() and not _alive(int(pid)):
            _finish_leftover(out, leftover, leftover)


def _finish_leftover(out: Path, leftover: Path, previous: Path) -> None:
    if previous.is_dir() and not os.path.lexists(out):
        os.replace(previous, out)
        log.warning("%s: restored it from %s, left by an interrupted write", out, previous)
    shutil.rmtree(leftover, ignore_errors=True)
    log.info("%s: removed %s, left by an interrupted write", out, leftover.name)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _make_work_dir(out: Path) -> tuple[Path, int]:
    """A hidden folder beside `out`, locked; another process's cleaning may win the lock first: try again."""
    for _ in range(100):
        work = Path(tempfile.mkdtemp(prefix=f".{out.name}{WORK_TAG}", dir=out.parent))
        fd = try_lock(work, directory=True)
        if fd is not None:
            return work, fd
    raise ArpctlError(f"{out.parent}: cannot create a private folder for writing {out.name}")


@contextlib.contextmanager
def atomic_dir(out: str | os.PathLike, force: bool = False, kind: OutputKind | None = None) -> Iterator[Path]:
    """Yield an empty folder; when the block succeeds it becomes `out` in one rename.

    `out` must be free (absent or an empty folder), or, with `force`, an output arpctl wrote of
    `kind` (anything, when kind is None). The rename re-checks that: an output that appeared at
    `out` meanwhile, or replaced the one --force was given for, is kept and this write refused.
    A crash or Ctrl-C leaves at most a hidden `.out.tmp-*` folder, which the next write to `out` removes.
    """
    out = Path(out)
    clean_interrupted(out)
    replacing = _identity(out) if check_replaceable(out, force, kind) else None
    out.parent.mkdir(parents=True, exist_ok=True)
    work, fd = _make_work_dir(out)
    try:
        new = work / "new"
        new.mkdir()
        os.chmod(new, 0o777 & ~_umask())  # mkdtemp's 0700 would make every dataset private
        yield new
        _install(new, out, work, replacing, kind)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        os.close(fd)


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


def _install(new: Path, out: Path, work: Path, replacing: tuple[int, int] | None,
             kind: OutputKind | None) -> None:
    now = _identity(out)
    if replacing is not None and now is not None:
        if now != replacing or (kind is not None and not kind.written_by_arpctl(out)):
            raise ArpctlError(f"{out}: was replaced by something else while this command ran; "
                              "kept it and wrote nothing")
        os.replace(out, work / "old")  # parked inside the locked folder: a crash now is undone next time
        try:
            os.replace(new, out)
        except BaseException:
            os.replace(work / "old", out)
            raise
        return
    try:
        os.rename(new, out)  # replaces at most an empty folder: never a file or a filled folder
    except OSError as err:
        if err.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
            raise ArpctlError(f"{out}: appeared while this command ran; kept it and wrote nothing "
                              "(use --force to replace it)") from None
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ArpctlError(f"{path}: not found") from None
    except json.JSONDecodeError as err:
        raise ArpctlError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
