"""The package's import graph: no module imports itself back through others, and the layers point one way.

Every `import` counts, at the top of a module or inside a function: a circle through a deferred import is still
a circle for whoever reads the code. `__init__` modules are left out as they only name their package's parts.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bev_connector"
# Only the entry points may import the experiment runner: nothing it is built from reaches back up to it.
EXPERIMENTS_USERS = ("bev_connector.experiments", "bev_connector.cli")


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The package's modules that `path` imports (`from .x import y` counts as `.x`, or `.x.y` if a module)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package.split(".")
            if node.level:
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                if f"{target}.{alias.name}" in modules:
                    found.add(f"{target}.{alias.name}")
                elif target in modules:
                    found.add(target)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name in modules)
    return {m for m in found if m != name}


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    modules = set(paths)
    return {name: _imports(path, modules) for name, path in paths.items() if path.name != "__init__.py"}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of `graph` (as a path that ends where it starts), or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for dependency in sorted(graph[node]):
            if dependency not in graph:
                continue
            if state.get(dependency) == 1:
                return stack[stack.index(dependency) :] + [dependency]
            if dependency not in state and (found := visit(dependency)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_import_graph_has_no_circle(graph):
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_the_cycle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_lower_layer_imports_the_experiments(graph):
    offenders = {
        module: sorted(d for d in deps if d.startswith("bev_connector.experiments"))
        for module, deps in graph.items()
        if not module.startswith(EXPERIMENTS_USERS)
    }
    assert not {m: d for m, d in offenders.items() if d}


def test_the_evaluation_layer_does_not_import_training_recipes_or_the_cli(graph):
    # eval/ holds metrics, scoring, baselines, evaluation and prediction: the trainer may use it, not the reverse
    # of the recipe (which is built on top of both)
    offenders = {
        module: sorted(
            d for d in deps if d.startswith(("bev_connector.training.recipe", "bev_connector.cli"))
        )
        for module, deps in graph.items()
        if module.startswith("bev_connector.eval")
    }
    assert not {m: d for m, d in offenders.items() if d}


def test_no_module_reads_the_checkout():
    # an installed wheel has no recipes/ or docs/ beside it: paths are found as package data instead
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        assert "parents[2]" not in text and "REPO_ROOT" not in text, path


# the design notes the project started from, which are not part of the repository (spelt in two pieces so
# that this file does not cite them either)
MISSING_DOCUMENT = "DESIGN" + ".md"


def test_no_module_cites_a_document_the_repository_does_not_have():
    root = PACKAGE.parent
    for path in [*PACKAGE.rglob("*.py"), *(root / "recipes").rglob("*"), *(root / "hub_cards").rglob("*")]:
        if path.is_file() and path.suffix in {".py", ".yaml", ".md"}:
            assert MISSING_DOCUMENT not in path.read_text(), path
