"""The architecture as a test: imports flow cameras <- pipeline <- synth <- synth.diagnosis <- synth.app, no cycles.

Every module's imports of the project's own modules (at any depth, inside
functions too) are read from its source with ``ast``; a module may import
only from its own layer or those below it, and the graph of the project's
modules has no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("cameras", "pipeline", "synth")
#: Layers, lowest first; a module's layer is the longest prefix that matches.
LAYERS = ("cameras", "pipeline", "synth", "synth.diagnosis", "synth.app")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = p
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")
                base = ".".join(up[: len(up) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names}
    # the project's modules only, each import resolved to the module it names
    return {m for m in found if m in MODULES and m != name}


def _layer(name: str) -> int:
    return max(k for k, prefix in enumerate(LAYERS) if name == prefix or name.startswith(prefix + "."))


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_flow_downwards(name):
    up = sorted(m for m in GRAPH[name] if _layer(m) > _layer(name))
    assert not up, f"{name} (layer {LAYERS[_layer(name)]}) imports from a layer above it: {up}"


def test_no_import_cycle():
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(GRAPH[n]):
            if m.startswith(n + ".") or n.startswith(m + "."):
                continue  # a package and its own submodules
            if state.get(m) == 1:
                cycle = stack[stack.index(m):] + [m]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if state.get(m) is None:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(GRAPH):
        if state.get(n) is None:
            visit(n)
