"""The package's imports flow one way (docs/architecture.md).

The graph is read from the source with ``ast``, function-level imports included: a lazy import
that reaches up is still a loop in the design. Two checks: no module imports itself through
others (no cycle), and no module imports from a layer above its own.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent / "curate"

LAYERS: list[tuple[str, ...]] = [
    ("curate", "curate.errors", "curate.seeding", "curate.config", "curate.fileio", "curate.bullet",
     "curate.cliutil"),
    ("curate.sources", "curate.mesh"),
    ("curate.manifest",),
    ("curate.sets",),
    ("curate.build",),
    ("curate.sim",),
    ("curate.episodes",),
    ("curate.evaluation",),
    ("curate.rl",),
    ("curate.policies",),
    ("curate.export",),
    ("curate.cli",),
]
"""Bottom to top, as docs/architecture.md draws them. A module may import from its own layer
and the layers below."""

TOP = len(LAYERS) - 1
SHIMS = {"curate.eval", "curate.baselines"}
"""Deprecated import paths (one release): they re-export from below and sit at the top."""


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module -> the curate modules it imports anywhere in its body (its own packages left out)."""
    files = {module_name(p, root): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    pkg = pkg[: len(pkg) - node.level + 1]
                    base = ".".join(pkg + ([base] if base else []))
                targets = [f"{base}.{a.name}" for a in node.names] + [base]
            for t in targets:
                while t and t not in files:
                    t = t.rpartition(".")[0]
                if t:
                    deps.add(t)
        graph[name] = {d for d in deps if d != name and not name.startswith(d + ".")}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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


def layer_of(module: str) -> int:
    """The module's layer: that of the longest listed prefix; a package's ``cli`` module and
    the shims belong to the command line at the top."""
    if module in SHIMS or module.rsplit(".", 1)[-1] == "cli":
        return TOP
    best, rank = -1, None
    for i, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and len(n) > best:
                best, rank = len(n), i
    if rank is None:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS and docs/architecture.md")
    return rank


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{a} (layer {layer_of(a)}) imports {b} (layer {layer_of(b)})"
                  for a, deps in graph.items() for b in deps if layer_of(b) > layer_of(a))


def test_no_import_cycles():
    graph = import_graph()
    assert len(graph) > 100, "the walk found too few modules"
    assert cycles(graph) == []


def test_layers_point_down():
    assert upward_imports(import_graph()) == []


def test_every_module_has_a_layer():
    for m in import_graph():
        layer_of(m)


def test_the_checks_catch_a_planted_loop(tmp_path):
    pkg = tmp_path / "curate"
    (pkg / "sim").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sim" / "__init__.py").write_text("")
    (pkg / "manifest.py").write_text("def f():\n    from curate.sim import env\n")
    (pkg / "sim" / "env.py").write_text("from curate.manifest import f\n")
    graph = import_graph(pkg)
    assert graph["curate.manifest"] == {"curate.sim", "curate.sim.env"}
    assert cycles(graph) == [["curate.manifest", "curate.sim.env"]]
    assert "curate.manifest (layer 2) imports curate.sim.env (layer 5)" in upward_imports(graph)


def test_docs_draw_the_same_layers():
    doc = (ROOT.parent / "docs" / "architecture.md").read_text()
    for names in LAYERS:
        for n in names:
            short = n.removeprefix("curate.") if n != "curate" else "curate"
            assert f"`{short}`" in doc or f"`{short}/`" in doc, f"docs/architecture.md does not name {short}"


@pytest.mark.parametrize("old", ["curate.eval", "curate.baselines"])
def test_old_paths_warn_and_still_work(old):
    import importlib
    import sys
    import warnings

    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert any(issubclass(x.category, DeprecationWarning) for x in w)
    assert mod.get_policy("passive").name == "passive"
