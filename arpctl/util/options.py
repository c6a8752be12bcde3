"""Checks of command-line numbers that several commands share: one wording for each refusal (exit 2)."""

from __future__ import annotations

import math

from arpctl.util.errors import UsageError


def check_at_least(option: str, value: float | None, minimum: float) -> None:
    """`value` (None: not given) is a finite number >= minimum."""
    if value is not None and not (math.isfinite(value) and value >= minimum):
        raise UsageError(f"{option}: expected {'a finite number ' if isinstance(value, float) else ''}"
                         f">= {minimum}, got {value}")


def check_image_size(option: str, value: int) -> None:
    """A camera resolution the renderer and the video encoder both take."""
    if value < 8 or value % 2:
        raise UsageError(f"{option}: expected an even number >= 8, got {value}")
