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


def _closure(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every node ``start`` reaches in ``graph`` (not itself unless through a cycle)."""
    seen: set[str] = set()
    todo = list(graph.get(start, ()))
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(graph.get(m, ()))
    return seen


def _reachable(start: str) -> set[str]:
    return _closure(GRAPH, start)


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


def _package(module: str) -> str:
    """The top-level part of coocc a module belongs to (``coocc.data``, ``coocc.config``)."""
    return ".".join(module.split(".")[:2])


def test_no_package_imports_one_that_imports_it_back():
    packages: dict[str, set[str]] = {}
    for m, targets in GRAPH.items():
        packages.setdefault(_package(m), set()).update(
            _package(t) for t in targets if _package(t) != _package(m)
        )

    cycles = sorted(p for p in packages if p in _closure(packages, p))
    assert not cycles, cycles


@pytest.mark.parametrize(
    ("module", "above"),
    [
        ("coocc.config", "coocc.data"),  # labels and benchmark grids sit below both
        ("coocc.viz", "coocc.synth"),  # pictures read data, not the generator
        ("coocc.labels", "coocc.data"),
        ("coocc.grids", "coocc.data"),
    ],
)
def test_a_module_does_not_reach_up(module: str, above: str):
    upward = sorted(t for t in _reachable(module) | GRAPH[module] if t.startswith(above))
    assert not upward, upward


def test_private_modules_stay_in_their_package():
    """``pkg._mod`` is imported from inside ``pkg`` only; the native module by ``coocc.ops``."""
    leaks = []
    for m, targets in GRAPH.items():
        for t in targets:
            name = t.rpartition(".")[2]
            if not name.startswith("_"):
                continue
            owner = "coocc.ops" if t == "coocc._native" else t.rpartition(".")[0]
            if not (m == owner or m.startswith(owner + ".")):
                leaks.append((m, t))
    assert not leaks, sorted(leaks)


BENCHMARKS = PACKAGE.parents[1] / "benchmarks"


def _benchmark_imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    return found


def test_benchmarks_import_no_test_and_no_benchmark_imports_one_back():
    graph = {f"benchmarks.{p.stem}": _benchmark_imports(p) for p in BENCHMARKS.glob("*.py")}
    from_tests = sorted(
        (m, t) for m, ts in graph.items() for t in ts if t == "tests" or t.startswith("tests.")
    )
    assert not from_tests, from_tests
    edges = {m: {t for t in ts if t in graph and t != m} for m, ts in graph.items()}

    cycles = sorted(m for m in edges if m in _closure(edges, m))
    assert not cycles, cycles
