"""The folders are the pipeline: a module imports only its own layer and the layers before it.

Imports are read from the source (ast), the lazy ones inside functions included, so the check
needs no heavy dependency and sees what importing alone would not.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "arpctl"

# Top-level names inside arpctl -> layer, in the order of the data path (docs/ARCHITECTURE.md).
LAYERS = {
    "arpctl": 0,          # the package itself (__version__)
    "util": 0,
    "config": 1,          # the option schema every layer from the method up reads
    "data": 2,
    "envs": 2,            # simulators: sources collect demos in them, evaluate rolls out in them
    "sources": 3,
    "quantizers": 4, "models": 4, "heads": 4,
    "train": 5,
    "evaluate": 6,
    "ablate": 7,
    "commands": 8,
    "cli": 9, "__main__": 9,
}


def _top_level(dotted: str) -> str:
    parts = dotted.split(".")
    return parts[1] if len(parts) > 1 else "arpctl"


def _imported(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, top-level name inside arpctl) of every arpctl import in a module."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, _top_level(a.name)) for a in node.names
                      if a.name == "arpctl" or a.name.startswith("arpctl.")]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"line {node.lineno}: relative import (use arpctl.<layer>...)"
            if node.module == "arpctl":  # from arpctl import x: x may be a layer
                found += [(node.lineno, a.name if a.name in LAYERS else "arpctl") for a in node.names]
            elif node.module and node.module.startswith("arpctl."):
                found.append((node.lineno, _top_level(node.module)))
    return found


MODULES = sorted(PACKAGE.rglob("*.py"))


def _layer_of(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else ("arpctl" if rel.stem == "__init__" else rel.stem)


def test_every_module_has_a_layer():
    assert {_layer_of(p) for p in MODULES} <= set(LAYERS)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_import_reaches_up(path):
    layer = _layer_of(path)
    tree = ast.parse(path.read_text(), str(path))
    wrong = [f"line {line}: {layer} imports {target}" for line, target in _imported(tree)
             if LAYERS[target] > LAYERS[layer] or (target == "commands" and layer not in ("commands", "cli"))]
    assert not wrong, f"{path.relative_to(PACKAGE)}: " + "; ".join(wrong)


def test_checking_train_options_needs_no_torch():
    """`ablate --plan` checks every cell's train line: parsing and building configs must not import torch."""
    import subprocess
    import sys

    # check_cell_options imports what it needs when called, so the check must run, not just import
    code = ("import sys; from pathlib import Path; "
            "from arpctl.ablate.cells import Cell, Column; from arpctl.ablate.driver import check_cell_options; "
            "check_cell_options([Cell(Column('t', 'data'), 'v', 0, Path('cell'), ['--head', 'mlp'])]); "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
