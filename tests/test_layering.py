"""Layering (DESIGN.md): which folders of the package may import which.

- geometry imports nothing else of ours; robots only geometry and types (direct imports);
- the viewer imports inference and data, never training: nothing viz/ reaches, through any chain of
  imports (lazy ones inside functions included), is in train/;
- model never imports sim, annotate, plan or train (nor, through them, anything above; model/official's
  release evaluation does use eval.metrics, the one copy of the A.8 metrics);
- data opening belongs in data/: data/ reaches no train/, eval/, plan/, viz/, sim/ or annotate/ module;
- evaluation loads models and opens data through model/ and data/: eval/ reaches no train/ (nor plan/, viz/,
  sim/, annotate/);
- plan talks to a world model only through a dynamics callable: only the modules that build dynamics
  (dynamics, official_dynamics, runner.build_dynamics) and the CLI module import pointworld.model; the
  planner itself (mppi, costs, splines, executor, ...) never does, and nothing in plan/ reaches train/.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import pointworld

PACKAGE = Path(pointworld.__file__).parent

# plan/ modules that turn a world model into a dynamics callable (or load one, in the CLI).
PLAN_MODEL_USERS = ("commands.py", "dynamics.py", "official_dynamics.py", "runner.py")


def _runtime_imports(path: Path) -> set[str]:
    """Modules a file imports when run (anywhere in it), skipping `if TYPE_CHECKING:` blocks.

    `from pointworld.a import b` counts as importing pointworld.a and, where b is a module, pointworld.a.b.
    """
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
            names = (f"{node.module}.{alias.name}" for alias in node.names)
            found.update(n for n in names if _module_file(n))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    return found


def _module_file(name: str) -> Path | None:
    """The file of module `name` inside the package, or None (not ours, or not a module)."""
    if name != "pointworld" and not name.startswith("pointworld."):
        return None
    path = PACKAGE.joinpath(*name.split(".")[1:])
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    return None


def _reached(folder: str) -> dict[str, str | None]:
    """Every module of ours that the modules of `folder` reach through imports: {module: the module that
    imported it (None for the folder's own files)}, so a failure can print the chain."""
    start = [f"pointworld.{folder}.{p.relative_to(PACKAGE / folder).with_suffix('').as_posix().replace('/', '.')}"
             for p in sorted((PACKAGE / folder).rglob("*.py"))]  # fmt: skip
    seen: dict[str, str | None] = {}
    todo: list[tuple[str, str | None]] = [(m.removesuffix(".__init__"), None) for m in start]
    while todo:
        name, via = todo.pop()
        if name in seen:
            continue
        seen[name] = via
        todo += [(m, name) for m in _runtime_imports(_module_file(name)) if _module_file(m)]
    return seen


def _chain(seen: dict[str, str | None], name: str) -> str:
    links = [name]
    while seen[links[-1]] is not None:
        links.append(seen[links[-1]])
    return " <- ".join(links)


def _in(name: str, folders: tuple[str, ...]) -> bool:
    return any(name == f"pointworld.{f}" or name.startswith(f"pointworld.{f}.") for f in folders)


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


@pytest.mark.parametrize(
    "folder, forbidden",
    [
        ("viz", ("train",)),
        ("model", ("sim", "annotate", "plan", "train", "viz", "demo")),
        ("data", ("train", "eval", "plan", "viz", "sim", "annotate", "demo")),
        ("plan", ("train", "viz")),
        ("eval", ("train", "plan", "viz", "sim", "annotate", "demo")),
    ],
)
def test_folder_never_reaches_upper_layers(folder, forbidden):
    seen = _reached(folder)
    assert len([m for m in seen if m.startswith(f"pointworld.{folder}.")]) >= 3  # the walk found the folder
    bad = sorted(_chain(seen, m) for m in seen if _in(m, forbidden))
    assert not bad, f"{folder}/ reaches {forbidden}:\n" + "\n".join(bad)


def test_plan_reaches_a_world_model_only_through_dynamics_modules():
    users = []
    for path in sorted((PACKAGE / "plan").glob("*.py")):
        if any(_in(m, ("model",)) for m in _runtime_imports(path)):
            users.append(path.name)
    assert "dynamics.py" in users or "official_dynamics.py" in users  # the rule sees real imports
    assert not set(users) - set(PLAN_MODEL_USERS), f"plan modules importing pointworld.model: {users}"


def test_the_walk_follows_lazy_imports_inside_functions(tmp_path):
    """The checker itself: an import inside a function body counts, one under TYPE_CHECKING does not."""
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pointworld.train.loss\n"
        "def f():\n    from pointworld.model import registry\n",
        encoding="utf-8",
    )
    found = _runtime_imports(src)
    assert "pointworld.model.registry" in found and "pointworld.model" in found
    assert not any(m.startswith("pointworld.train") for m in found)
