"""The one JSON-lines reader: metrics.jsonl, eval.jsonl and the like.

A run folder's .jsonl files are appended to while a run trains, so a crash can leave the last
line cut in half. Readers that must carry on (summaries, tables, curves) skip such lines; the
file itself is never rewritten here.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Literal

from arpctl.util.errors import DataError

log = logging.getLogger("arpctl")

BadLines = Literal["raise", "skip", "warn"]


def read_jsonl(path: str | Path, *, bad_lines: BadLines = "raise", require_number: str | None = None) -> list:
    """The JSON values of a .jsonl file, in order; [] when the file does not exist. Blank lines are skipped.

    A bad line is one that is not JSON or, with `require_number`, not an object holding a finite
    number (not a bool) under that key. `bad_lines` says what happens to it: "raise" (the
    json.JSONDecodeError, or a DataError naming path:line), "skip" (silently: the tolerant policy,
    for files a crash may have cut) or "warn" (skip it with a warning naming path:line).
    """
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            value = json.loads(line)
        except json.JSONDecodeError as err:
            if bad_lines == "raise":
                raise
            if bad_lines == "warn":
                log.warning("%s:%d: skipped, not valid JSON (%s)", path, lineno, err.msg)
            continue
        if require_number is not None and not _has_number(value, require_number):
            problem = f"expected a JSON object with a numeric \"{require_number}\""
            if bad_lines == "raise":
                raise DataError(f"{path}:{lineno}: {problem}")
            if bad_lines == "warn":
                log.warning("%s:%d: skipped, %s", path, lineno, problem)
            continue
        records.append(value)
    return records


def _has_number(value, key: str) -> bool:
    number = value.get(key) if isinstance(value, dict) else None
    return isinstance(number, (int, float)) and not isinstance(number, bool) and math.isfinite(number)
