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


#: Every module of the package and the service, bottom layer first. A module may import
#: its own layer and the ones below, never one above; ``"pkg.*"`` is every module under
#: ``pkg`` (the package's ``__init__`` is named on its own). A new module belongs to no
#: layer until it is named here, and the test says so.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("foundations", ("dispatch.errors", "dispatch.options", "dispatch.cache",
                     "dispatch.validation")),
    ("model", ("dispatch.model", "dispatch.model.*")),
    ("market", ("dispatch.market", "dispatch.market.*")),
    ("control", ("dispatch.control", "dispatch.control.*")),
    ("integrate", ("dispatch.integrate", "dispatch.integrate.*")),
    ("io", ("dispatch.io", "dispatch.io.*")),
    ("schema", ("dispatch.schema", "dispatch.events")),
    ("scenario", ("dispatch.scenario",)),
    ("results", ("dispatch.failure", "dispatch.result", "dispatch.plots")),
    ("run", ("dispatch.estimate", "dispatch.plan", "dispatch.loops", "dispatch.simulate", "dispatch.budget", "dispatch.batch",
             "dispatch.analysis")),
    ("facade", ("dispatch", "dispatch.cli")),
    ("service state", ("api.settings", "api.store", "api.problems", "api.results", "api.trajectories",
                       "api.schemas", "api.openapi", "api.inputs", "api.limits")),
    ("service jobs", ("api.worker", "api.workers", "api.cluster", "api.runtime")),
    ("service requests", ("api.errors", "api.deps")),
    ("service routes", ("api.routes", "api.routes.*")),
    ("service app", ("api", "api.main", "api.server", "api.cli")),
)  # fmt: skip


def _layers_of(module: str, layers=LAYERS) -> list[int]:
    out = []
    for k, (_, patterns) in enumerate(layers):
        for pattern in patterns:
            if module == pattern or (pattern.endswith(".*") and module.startswith(pattern[:-1])):
                out.append(k)
                break
    return out


def _layering_problems(edges: dict[str, set[str]], layers=LAYERS) -> list[str]:
    """Modules in no layer or in two, and every import of a module in a higher layer."""
    out = []
    where = {}
    for module in sorted(edges):
        found = _layers_of(module, layers)
        if len(found) != 1:
            names = [layers[k][0] for k in found]
            out.append(f"{module} is in {len(found)} layers {names}: name it in exactly one")
        else:
            where[module] = found[0]
    for module in sorted(edges):
        for target in sorted(edges[module]):
            if module in where and target in where and where[target] > where[module]:
                out.append(
                    f"{module} ({layers[where[module]][0]}) imports {target} "
                    f"({layers[where[target]][0]}), a higher layer"
                )
    return out


def test_every_module_has_one_layer_and_imports_only_downwards():
    assert _layering_problems(_graph()) == []


def test_the_layering_check_itself():
    """A module without a layer, one in two layers and an upward import are all found."""
    layers = (("low", ("p.a", "p.b.*")), ("high", ("p.c", "p.b.x")))
    edges = {"p.a": {"p.c"}, "p.c": {"p.a"}, "p.b.x": set(), "p.new": set()}
    found = _layering_problems(edges, layers)
    assert any(f.startswith("p.new is in 0 layers") for f in found)
    assert any(f.startswith("p.b.x is in 2 layers") for f in found)
    assert "p.a (low) imports p.c (high), a higher layer" in found
    assert not any(f.startswith("p.c (high) imports") for f in found)


def test_control_does_not_import_the_schema():
    """The gains are declared in control (dispatch.control.section); the schema assembles them."""
    edges = _graph()
    assert not [(m, t) for m, ts in edges.items() if m.startswith("dispatch.control")
                for t in ts if t in ("dispatch.schema", "dispatch.scenario")]  # fmt: skip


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
