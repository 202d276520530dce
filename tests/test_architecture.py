"""The house: data flows one way, the library never imports the service, modules stay readable.

The import graph is read from the source (every ``import`` and ``from … import``
statement, at any depth, except those under ``if TYPE_CHECKING:``), so an import
hidden in a function to dodge a cycle counts like any other.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("dispatch", "api")
#: A module longer than this states at its top why it is not split.
MAX_LINES = 800


def _modules() -> dict[str, pathlib.Path]:
    mods = {}
    for package in PACKAGES:
        for f in (ROOT / package).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


MODULES = _modules()


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the import nodes under ``if TYPE_CHECKING:`` (annotations only)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            is_pkg = MODULES[module].name == "__init__.py"
            parts = module.split(".")[: len(module.split(".")) - node.level + (1 if is_pkg else 0)]
            base = ".".join([*parts, base] if base else parts)
        names = [base] + [f"{base}.{a.name}" for a in node.names]
    return [n for n in names if n in MODULES and n != module]


def _graph() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skip = _type_checking_nodes(tree)
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in skip:
                for target in _targets(module, node):
                    # importing a submodule runs its package's __init__ first: not an edge
                    if not module.startswith(target + "."):
                        edges[module].add(target)
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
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

    for v in edges:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle():
    assert _cycles(_graph()) == []


def test_the_library_never_imports_the_service():
    bad = {m: sorted(t for t in ts if t.split(".")[0] == "api")
           for m, ts in _graph().items() if m.split(".")[0] == "dispatch"}  # fmt: skip
    assert {m: ts for m, ts in bad.items() if ts} == {}


def test_lower_layers_do_not_import_upper_ones():
    """The subpackages sit below the facade modules that assemble them."""
    lower = ("dispatch.model", "dispatch.market", "dispatch.control", "dispatch.integrate",
             "dispatch.io", "dispatch.errors", "dispatch.options", "dispatch.cache")  # fmt: skip
    upper = ("dispatch.simulate", "dispatch.analysis", "dispatch.batch", "dispatch.cli",
             "dispatch.plots", "dispatch.result")  # fmt: skip
    edges = _graph()
    bad = [
        (m, t)
        for m, ts in edges.items()
        if m.startswith(lower)
        for t in ts
        if t.startswith(upper)
    ]
    assert bad == []


def test_detects_a_cycle():
    """The check itself: a two-module cycle is found."""
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]


@pytest.mark.parametrize("module", sorted(MODULES))
def test_long_modules_say_why(module):
    text = MODULES[module].read_text(encoding="utf-8")
    if text.count("\n") <= MAX_LINES:
        return
    doc = ast.get_docstring(ast.parse(text)) or ""
    assert "Why one module" in doc, f"{module} has {text.count(chr(10))} lines and no reason"
