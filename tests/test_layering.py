"""The package's layers import only downward (docs/contributing.md, "Layering"): read off every
module's import statements, including the ones inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mmar"
# layer -> the mmar subpackages it must not import
FORBIDDEN = {
    "layout": {"*"},
    "body": {"*"},
    "data": {"models", "stages", "families", "eval", "pipeline", "official"},
    "models": {"data", "stages", "families", "eval", "pipeline", "official"},
    "eval": {"stages", "families", "pipeline"},
    "stages": {"families", "pipeline"},
}


def imported(path: Path) -> set[str]:
    """The first part after ``mmar.`` of every mmar module ``path`` imports."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
    return {n.split(".")[1] for n in names if n.startswith("mmar.") and n.count(".") >= 1}


def modules(layer: str) -> list[Path]:
    folder = PACKAGE / layer
    return sorted(folder.rglob("*.py")) if folder.is_dir() else [PACKAGE / f"{layer}.py"]


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_a_layer_imports_only_what_is_below_it(layer):
    assert modules(layer), layer
    for path in modules(layer):
        used = imported(path) - {layer}
        banned = used if "*" in FORBIDDEN[layer] else used & FORBIDDEN[layer]
        assert not banned, f"{path.relative_to(PACKAGE.parent)} imports mmar.{sorted(banned)}"


def test_the_checker_sees_imports_inside_functions(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from mmar.stages.base import Stage\n")
    assert imported(module) == {"stages"}
