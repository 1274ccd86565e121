"""Layering (DESIGN.md): geometry imports nothing else of ours; robots only geometry and types."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import pointworld

PACKAGE = Path(pointworld.__file__).parent


def _runtime_imports(path: Path) -> set[str]:
    """Modules a file imports when run (anywhere in it), skipping `if TYPE_CHECKING:` blocks."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    return found


@pytest.mark.parametrize(
    "folder, allowed",
    [
        ("geometry", ("pointworld.geometry",)),
        ("robots", ("pointworld.geometry", "pointworld.robots", "pointworld.types")),
    ],
)
def test_folder_imports_only_lower_layers(folder, allowed):
    files = sorted((PACKAGE / folder).glob("*.py"))
    assert files
    for path in files:
        ours = {m for m in _runtime_imports(path) if m == "pointworld" or m.startswith("pointworld.")}
        bad = sorted(m for m in ours if not any(m == a or m.startswith(a + ".") for a in allowed))
        assert not bad, f"{folder}/{path.name} imports {bad}"
