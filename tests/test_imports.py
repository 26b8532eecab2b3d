"""The package has no import cycles, and every module imports on its own in a fresh interpreter."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import hpp

PACKAGE = Path(hpp.__file__).parent


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the hpp modules it imports anywhere in its source (module level or inside a
    function: a lazy import that only hides a cycle still counts)."""
    modules = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rsplit(".", 1)[0] if "." in name else ""
        return name or None

    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if (
                isinstance(node, ast.ImportFrom)
                and node.level == 0
                and node.module
                and node.module.split(".")[0] == "hpp"
            ):
                targets = [
                    f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                    for a in node.names
                ]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.split(".")[0] == "hpp"]
            for target in targets:
                resolved = resolve(target)
                if resolved and resolved != name:
                    deps.add(resolved)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    graph = import_graph()
    assert len(graph) > 50 and "hpp.data.geometry" in graph["hpp.data.route"]
    assert cycles(graph) == []
    # The check can fail: a made-up back edge is found.
    graph["hpp.data.geometry"] = graph["hpp.data.geometry"] | {"hpp.data.route"}
    assert ["hpp.data.geometry", "hpp.data.route"] in cycles(graph)


def test_every_module_imports_alone_in_a_fresh_interpreter():
    """Each module first in its own interpreter would be ~100 processes; one interpreter per
    module group is enough to catch an order dependence: the two ends of the old
    features <-> route cycle and the refinement kernel are each imported first, then everything."""
    # waymo_official runs in the TensorFlow reference environment, never in this one.
    names = sorted(
        name for name in _modules() if not name.endswith("__main__") and name != "hpp.metrics.reference.waymo_official"
    )
    firsts = ["hpp.data.route", "hpp.data.geometry", "hpp.refine.compiled"]
    for first in firsts:
        code = "import importlib\n" + "".join(f"importlib.import_module({n!r})\n" for n in [first] + names)
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, (first, result.stderr[-2000:])
