"""Ablation specs: one TOML file per paper table in the repository's top-level ablations/ folder.

A spec names the table (title, caption), the metric its cells hold, the check-mark columns the
paper prints (core ablation: Align, IRH) and the ordered variants. A variant's `args` are the
extra `arpctl train` flags on top of the ARP defaults; exactly one variant is the full ARP
default (`default = true`). `paper` holds the paper's published numbers (percent) per benchmark,
for comparison only. `baselines` (optional) names reference policies from BASELINES trained beside
the variants on the same data, seeds and evaluation, e.g. `baselines = ["bc"]`.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from arpctl.util.errors import UsageError

SPEC_DIR = Path(__file__).resolve().parents[2] / "ablations"

_TOP_KEYS = {"title", "caption", "marker_columns", "metric", "variants", "baselines"}
_METRIC_KEYS = {"key", "label", "unit", "higher_is_better"}
_VARIANT_KEYS = {"name", "label", "args", "markers", "paper", "default"}
_SLUG = re.compile(r"^[a-z0-9][a-z0-9._-]*$")  # a variant name becomes a folder name


@dataclass(frozen=True)
class Baseline:
    name: str          # its cells' folder name (no variant may take it)
    label: str         # its table row
    args: list[str]    # its `arpctl train` flags, instead of a variant's


# `--baseline NAME` / `baselines = [NAME]`: reference policies an ablation can add as a row
BASELINES = {"bc": Baseline("baseline-bc", "BC baseline", ["--policy", "bc"])}


def check_baselines(names, where: str) -> list[str]:
    """The names, checked against BASELINES, deduplicated in order."""
    for name in names:
        if name not in BASELINES:
            raise UsageError(f"{where}: unknown baseline {name!r} (expected one of {', '.join(BASELINES)})")
    return list(dict.fromkeys(names))


@dataclass(frozen=True)
class Metric:
    key: str                       # the summary field a cell reads, e.g. "success_rate"
    label: str
    unit: str = "%"                # "%": fractions printed as percentages; "": plain numbers
    higher_is_better: bool = True


@dataclass(frozen=True)
class Variant:
    name: str
    label: str
    args: list[str]
    markers: dict[str, bool] = field(default_factory=dict)
    paper: dict[str, float] = field(default_factory=dict)
    default: bool = False


@dataclass(frozen=True)
class AblationSpec:
    name: str
    title: str
    caption: str
    metric: Metric
    marker_columns: list[str]
    variants: list[Variant]
    path: Path
    baselines: list[str] = field(default_factory=list)   # names in BASELINES

    @property
    def default_variant(self) -> Variant:
        return next(v for v in self.variants if v.default)

    def variant(self, name: str) -> Variant:
        for v in self.variants:
            if v.name == name:
                return v
        raise UsageError(f"{self.path}: no variant {name!r} (expected one of "
                         f"{', '.join(v.name for v in self.variants)})")


def list_specs() -> list[str]:
    """The table names in ablations/, e.g. ['core', 'head', 'irh-steps', 'quantizer']."""
    return sorted(p.stem for p in SPEC_DIR.glob("*.toml"))


def load_spec(name_or_path: str | Path) -> AblationSpec:
    """A table name from ablations/ ('core') or a path to a spec file."""
    path = Path(name_or_path)
    if not (path.suffix == ".toml" or path.is_file()):
        path = SPEC_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise UsageError(f"unknown ablation table {str(name_or_path)!r} "
                             f"(expected one of {', '.join(list_specs())})")
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: not found") from None
    except tomllib.TOMLDecodeError as err:
        raise UsageError(f"{path}: not valid TOML ({err})") from None
    return _parse(path, doc)


def _parse(path: Path, doc: dict[str, Any]) -> AblationSpec:
    _check_keys(path, "", doc, _TOP_KEYS, required={"title", "metric", "variants"})
    marker_columns = _typed(path, "marker_columns", doc.get("marker_columns", []), list)
    for col in marker_columns:
        _typed(path, "marker_columns[]", col, str)
    metric = _parse_metric(path, _typed(path, "metric", doc["metric"], dict))
    raw_variants = _typed(path, "variants", doc["variants"], list)
    if not raw_variants:
        raise UsageError(f"{path}: variants: expected at least one [[variants]] entry")
    variants = [_parse_variant(path, i, raw, marker_columns) for i, raw in enumerate(raw_variants)]
    for attr in ("name", "label"):
        seen = [getattr(v, attr) for v in variants]
        dupes = sorted({x for x in seen if seen.count(x) > 1})
        if dupes:
            raise UsageError(f"{path}: variants: duplicate {attr} {', '.join(dupes)}")
    taken = sorted({v.name for v in variants} & {b.name for b in BASELINES.values()})
    if taken:
        raise UsageError(f"{path}: variants: the name {taken[0]} is reserved for a baseline's cells")
    baselines = _typed(path, "baselines", doc.get("baselines", []), list)
    for name in baselines:
        _typed(path, "baselines[]", name, str)
    defaults = [v.name for v in variants if v.default]
    if len(defaults) != 1:
        raise UsageError(f"{path}: variants: expected exactly one with default = true (the full ARP), "
                         f"got {len(defaults)}{': ' + ', '.join(defaults) if defaults else ''}")
    return AblationSpec(
        name=path.stem,
        title=_typed(path, "title", doc["title"], str),
        caption=_typed(path, "caption", doc.get("caption", ""), str),
        metric=metric,
        marker_columns=marker_columns,
        variants=variants,
        path=path,
        baselines=check_baselines(baselines, f"{path}: baselines"),
    )


def _parse_metric(path: Path, raw: dict[str, Any]) -> Metric:
    _check_keys(path, "metric.", raw, _METRIC_KEYS, required={"key"})
    unit = _typed(path, "metric.unit", raw.get("unit", "%"), str)
    if unit not in ("%", ""):
        raise UsageError(f"{path}: metric.unit: expected \"%\" or \"\", got {unit!r}")
    key = _typed(path, "metric.key", raw["key"], str)
    return Metric(
        key=key,
        label=_typed(path, "metric.label", raw.get("label", key), str),
        unit=unit,
        higher_is_better=_typed(path, "metric.higher_is_better", raw.get("higher_is_better", True), bool),
    )


def _parse_variant(path: Path, index: int, raw: Any, marker_columns: list[str]) -> Variant:
    where = f"variants[{index}]"
    raw = _typed(path, where, raw, dict)
    _check_keys(path, f"{where}.", raw, _VARIANT_KEYS, required={"name", "label", "args"})
    name = _typed(path, f"{where}.name", raw["name"], str)
    if not _SLUG.match(name):
        raise UsageError(f"{path}: {where}.name: expected a slug (lower-case letters, digits, . _ -), "
                         f"got {name!r}")
    args = _typed(path, f"{where}.args", raw["args"], list)
    for arg in args:
        _typed(path, f"{where}.args[]", arg, str)
    markers = _typed(path, f"{where}.markers", raw.get("markers", {}), dict)
    if set(markers) != set(marker_columns):
        raise UsageError(f"{path}: {where}.markers: expected exactly the marker columns "
                         f"{marker_columns}, got {sorted(markers)}")
    for col, value in markers.items():
        _typed(path, f"{where}.markers.{col}", value, bool)
    paper = _typed(path, f"{where}.paper", raw.get("paper", {}), dict)
    for col, value in paper.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UsageError(f"{path}: {where}.paper.{col}: expected a number, got {value!r}")
    return Variant(
        name=name,
        label=_typed(path, f"{where}.label", raw["label"], str),
        args=list(args),
        markers={col: markers[col] for col in marker_columns},
        paper={col: float(v) for col, v in paper.items()},
        default=_typed(path, f"{where}.default", raw.get("default", False), bool),
    )


def _check_keys(path: Path, prefix: str, raw: dict, allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise UsageError(f"{path}: unknown key {prefix}{unknown[0]} "
                         f"(expected one of {', '.join(sorted(allowed))})")
    missing = sorted(required - set(raw))
    if missing:
        raise UsageError(f"{path}: missing key {prefix}{missing[0]}")


def _typed(path: Path, field_name: str, value: Any, kind: type) -> Any:
    # bool is an int in Python; TOML keeps them apart, so do we.
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise UsageError(f"{path}: {field_name}: expected {kind.__name__}, got {value!r}")
    return value
