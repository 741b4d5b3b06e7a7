"""The package's import graph: layers only point down (docs/design.md §2)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "python"
PACKAGE = ROOT / "coocc"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _resolve(name: str) -> str | None:
    """The coocc module an import names (a package's submodule when it is one)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> set[str]:
    """Every coocc module ``module`` imports, at top level or inside functions."""
    tree = ast.parse(MODULES[module].read_text())
    package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            subs = [f"{base}.{a.name}" for a in node.names]
            # ``from pkg import submodule`` imports the submodule; other names, the package.
            names = [n for n in subs if n in MODULES]
            if len(names) < len(subs):
                names.append(base)
        for n in names:
            target = _resolve(n)
            if target is not None and target != module and target.startswith("coocc"):
                found.add(target)
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def _reachable(start: str) -> set[str]:
    seen: set[str] = set()
    todo = list(GRAPH[start])
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(GRAPH[m])
    return seen


def test_the_graph_sees_the_known_edges():
    assert "coocc.ops._dispatch" in GRAPH["coocc.ops.voxelize"]
    assert "coocc.models.coocc" in GRAPH["coocc.training.trainer"]


def test_no_module_imports_one_that_imports_it_back():
    cycles = sorted(m for m in MODULES if m in _reachable(m))
    assert not cycles, cycles


@pytest.mark.parametrize(
    "lower", ["coocc.evaluation", "coocc.metrics", "coocc.models", "coocc.data", "coocc.ops"]
)
def test_lower_layers_do_not_import_training_or_cli(lower):
    modules = [m for m in MODULES if m == lower or m.startswith(lower + ".")]
    upward = {
        (m, t)
        for m in modules
        for t in _reachable(m)
        if t.startswith(("coocc.training", "coocc.cli"))
    }
    assert not upward, sorted(upward)


def test_only_the_command_line_imports_the_experiments():
    importers = {
        m
        for m in MODULES
        if not m.startswith("coocc.experiments")
        and "coocc.experiments"
        in {t if not t.startswith("coocc.experiments.") else "coocc.experiments" for t in GRAPH[m]}
    }
    assert importers == {"coocc.cli"}, sorted(importers)
