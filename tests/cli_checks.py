"""What every refusal must look like: one `arpctl: error:` line on stderr, no traceback."""

from __future__ import annotations

from pathlib import Path


def one_error_line(capsys, skip: tuple[str, ...] = ()) -> str:
    """The error line; stderr lines starting with a prefix in `skip` (progress bars, logs) are left out."""
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith(skip)]
    assert len(err) == 1 and err[0].startswith("arpctl: error: ") and "Traceback" not in err[0], err
    return err[0]


def leftovers(folder: Path) -> list[str]:
    """Hidden entries in `folder`: what an interrupted or refused write could leave beside its output."""
    return sorted(p.name for p in Path(folder).iterdir() if p.name.startswith("."))
