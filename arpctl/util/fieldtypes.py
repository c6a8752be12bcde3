"""Does a value read from JSON or `--set` fit a dataclass field's declared type?

Configs and dataset descriptions come back from files a user may have edited: "128" for an
int, 1.5 for a seed, or null for a list must be named, not trained on.
"""

from __future__ import annotations

import dataclasses
import typing


def fits(value, tp) -> bool:
    """`value` is of type `tp` (int, float, bool, str, list[X], tuple[X, ...], dict); unknown types fit."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if origin in (list, tuple):
        return isinstance(value, (list, tuple)) and (not args or all(fits(v, args[0]) for v in value))
    if origin is dict or tp is dict:
        return isinstance(value, dict)
    return True


def describe(tp) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    if tp in names:
        return names[tp]
    if origin in (list, tuple) and args:
        return f"a list of {describe(args[0]).removeprefix('an ').removeprefix('a ')}s"
    return getattr(tp, "__name__", str(tp))


def first_misfit(obj) -> tuple[str, str] | None:
    """(field, expected type) of the first field of dataclass `obj` whose value does not fit, else None."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            continue
        if not fits(value, hints[f.name]):
            return f.name, describe(hints[f.name])
    return None
