"""The package table of ARCHITECTURE.md, enforced: who may import whom, and no import cycles.

Every import is counted, at module level or inside a function (a lazy import still couples the
two modules), and importing ``a.b.c`` also runs ``a/__init__.py`` and ``a/b/__init__.py``. Imports
under ``if TYPE_CHECKING:`` never run and are not counted.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "datagen", "stages", "annotation_ui", "training", "benchmarks")

# package -> the packages (or modules, by prefix) of ours it may import; itself is always allowed.
ALLOWED: dict[str, tuple[str, ...]] = {
    "schemas": (),
    "datagen": ("schemas",),
    "stages": ("datagen", "schemas"),
    "annotation_ui": ("datagen", "schemas"),
    "training": ("schemas", "datagen.geometry", "datagen.evaluation"),
    "benchmarks": ("datagen", "schemas", "training", "annotation_ui"),  # the library and the web app, never stages/
}


def module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool) -> set[str]:
    """Every module of ours that ``source`` (the text of ``module``) imports, anywhere in the file."""
    out: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    tree = ast.parse(source)
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and _is_type_checking(block.test)
                   for stmt in block.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.add(target)
            # `from pkg import mod` imports the submodule pkg.mod when there is one.
            out |= {f"{target}.{a.name}" for a in node.names}
    return {m for m in out if m.split(".")[0] in PACKAGES}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def import_graph(root: Path = REPO) -> dict[str, set[str]]:
    """module -> the modules of ours it imports (existing ones only, plus their parent packages)."""
    files = {module_name(p, root): p for pkg in PACKAGES for p in (root / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        deps = set()
        for target in imports_of(path.read_text(), mod, path.name == "__init__.py"):
            while target and target not in files:
                target = target.rpartition(".")[0]
            if not target:
                continue
            # importing a.b.c executes a and a.b first
            parts = target.split(".")
            deps |= {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
        deps.discard(mod)
        # a module's own parent packages run before it: that is not a dependency to check
        deps -= {".".join(mod.split(".")[:i]) for i in range(1, mod.count(".") + 1)}
        graph[mod] = deps
    return graph


def forbidden_imports(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for mod, deps in sorted(graph.items()):
        pkg = mod.split(".")[0]
        for d in sorted(deps):
            dpkg = d.split(".")[0]
            if dpkg == pkg:
                continue
            allowed = ALLOWED[pkg]
            if dpkg == "datagen" and d == "datagen" and any(a.startswith("datagen.") for a in allowed):
                continue  # datagen/__init__ runs before datagen.geometry; it holds nothing
            if not any(d == a or d.startswith(a + ".") for a in allowed):
                out.append(f"{mod} imports {d} ({pkg} may import {', '.join(allowed) or 'nothing of ours'})")
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_table_holds():
    assert forbidden_imports(import_graph()) == []


def test_there_are_no_import_cycles():
    assert cycles(import_graph()) == []


@pytest.mark.parametrize("source, expected", [
    ("from stages.candidates import X", "datagen.fake imports stages"),
    ("import training.dataset", "datagen.fake imports training"),
    ("def f():\n    from stages import sample\n", "datagen.fake imports stages"),
])
def test_the_check_fails_on_a_forbidden_import(tmp_path, source, expected):
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "stages" / "candidates.py").write_text("")
    (tmp_path / "stages" / "sample.py").write_text("")
    (tmp_path / "training" / "dataset.py").write_text("")
    (tmp_path / "datagen" / "fake.py").write_text(source)
    problems = forbidden_imports(import_graph(tmp_path))
    assert problems and problems[0].startswith(expected)


def test_the_check_finds_a_cycle_hidden_in_a_function(tmp_path):
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "datagen" / "engine.py").write_text("from datagen.executors import run\n")
    (tmp_path / "datagen" / "executors.py").write_text("def run():\n    from datagen import engine\n")
    assert cycles(import_graph(tmp_path)) == [["datagen.engine", "datagen.executors"]]


def test_training_pulls_in_no_workspace_code():
    """What training/ imports, transitively: the geometry and the AP evaluator, never the store or the engine."""
    graph = import_graph()
    seen: set[str] = set()
    todo = [m for m in graph if m.split(".")[0] == "training"]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += graph.get(m, ())
    allowed = ("training", "schemas", "datagen.geometry", "datagen.evaluation")
    reached = sorted(m for m in seen if m != "datagen" and not any(m == a or m.startswith(a + ".") for a in allowed))
    assert reached == [] and "datagen.evaluation.candidates" not in seen
