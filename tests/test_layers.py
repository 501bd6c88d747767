"""The house: every import of the library points down its layers and none runs in a circle.

The imports are read from the source (``ast``: every ``import`` and ``from ... import``, at any
depth, so a lazy import inside a function counts as much as one at the top), resolved to the
modules of this repository, and checked against the layers of docs/architecture.md:

* ``controller_node``: core (sets, model, solvers < constraints < rci < mpc < negotiation,
  monitor < loop) < design < node < cli; the core imports nothing but numpy, scipy and the
  solvers, the design layer only the file readers of ``protocol``;
* ``actuator_node``: core < files < sim < node < cli; its core imports nothing but numpy and scipy;
* ``protocol``: the file readers load neither pydantic, msgpack nor Zenoh;
* the two nodes never import each other; nothing of the library imports ``casestudy``.

A module may import its own layer or a lower one; a circle anywhere in the graph fails, with the
modules that form it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "controller_node", "actuator_node", "casestudy")

#: (module prefix, rank): a module has the rank of its longest matching prefix
RANKS = {
    "controller_node": [
        ("controller_node.core.sets", 0), ("controller_node.core.solvers", 0), ("controller_node.core.model", 0),
        ("controller_node.core.constraints", 1), ("controller_node.core.rci", 2), ("controller_node.core.mpc", 3),
        ("controller_node.core.negotiation", 4), ("controller_node.core.monitor", 4),
        ("controller_node.core.loop", 5), ("controller_node.core", 5),
        ("controller_node.design", 6), ("controller_node.node", 7), ("controller_node.cli", 8),
        ("controller_node", 9),
    ],
    "actuator_node": [
        ("actuator_node.core", 0), ("actuator_node.files", 1), ("actuator_node.sim", 2), ("actuator_node.node", 3),
        ("actuator_node", 4),
    ],
}
SOLVERS = {"numpy", "scipy", "piqp", "daqp"}
#: what each layer may import besides the standard library and its own package's lower layers
EXTERNAL = {
    "controller_node.core": SOLVERS,
    "controller_node.design": SOLVERS | {"protocol.casefile", "protocol.config", "protocol.composition",
                                         "protocol.constants", "protocol.keys"},
    "actuator_node.core": {"numpy", "scipy"},
    "actuator_node.files": {"numpy", "protocol.config", "protocol.constants"},
    "actuator_node.sim": {"numpy", "scipy", "protocol.casefile", "protocol.config", "protocol.constants",
                          "protocol.composition"},
}
#: modules of protocol that read files or name things: loaded by the design layers, so they must
#: not pull in pydantic, msgpack or Zenoh
PROTOCOL_PLAIN = ("protocol.constants", "protocol.config", "protocol.keys", "protocol.composition",
                  "protocol.casefile", "protocol.contract_store", "protocol.cli", "protocol.tap", "protocol.trace")
HEAVY = {"pydantic", "pydantic_core", "msgpack", "zenoh", "matplotlib"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


MODULES = _modules()


def _imports(mod: str, path: Path) -> list[tuple[int, str]]:
    """(line, imported module) for every import in the file: repository modules resolved to the
    deepest module that exists (``from pkg import sub`` names the submodule), others by name."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
            if subs:
                out += [(node.lineno, s) for s in subs]
            if len(subs) < len(node.names):
                out.append((node.lineno, target))
    return out


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _rank(mod: str) -> tuple[str, int] | None:
    top = mod.split(".")[0]
    best = None
    for prefix, rank in RANKS.get(top, ()):
        if (mod == prefix or mod.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, rank)
    return best


def _layer_of(mod: str) -> str | None:
    return next((p for p in sorted(EXTERNAL, key=len, reverse=True) if mod == p or mod.startswith(p + ".")), None)


def _is_stdlib(name: str) -> bool:
    return name.split(".")[0] in sys.stdlib_module_names or name == "__future__"


def cycles(graph: dict) -> list[list[str]]:
    """The circles of an import graph: Tarjan's strongly connected components with more than one
    module (or a module that imports itself)."""
    edges = {m: sorted({t for _, t in graph[m] if t in graph}) for m in graph}
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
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
            if len(comp) > 1 or v in edges[v]:
                out.append(sorted(comp))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for v in graph:
        if v not in index:
            visit(v)
    return out


def upward(graph: dict) -> list[str]:
    """Imports of a module of a higher layer of the same package."""
    bad = []
    for mod, imps in graph.items():
        mine = _rank(mod)
        for line, target in imps:
            if target.split(".")[0] != mod.split(".")[0] or mine is None:
                continue
            theirs = _rank(target)
            if theirs is not None and theirs[1] > mine[1]:
                bad.append(f"{mod}:{line} ({mine[0]}) imports {target} ({theirs[0]}), a layer above it")
    return bad


def forbidden(graph: dict) -> list[str]:
    """Imports a layer may not make (see EXTERNAL), imports between the nodes, and of casestudy."""
    bad = []
    for mod, imps in graph.items():
        top = mod.split(".")[0]
        layer = _layer_of(mod)
        for line, target in imps:
            where = f"{mod}:{line} imports {target}"
            ttop = target.split(".")[0]
            if {top, ttop} == {"controller_node", "actuator_node"}:
                bad.append(where + " (the two nodes meet only in protocol)")
            elif ttop == "casestudy" and top != "casestudy":
                bad.append(where + " (the library never imports the case study)")
            elif layer is not None and not _is_stdlib(target) and ttop != top:
                allowed = EXTERNAL[layer]
                if not any(target == a or target.startswith(a + ".") for a in allowed):
                    bad.append(where + f" (the layer {layer} may import only {', '.join(sorted(allowed))})")
    return bad


def test_no_import_runs_in_a_circle():
    found = cycles(GRAPH)
    assert not found, "imports in a circle: " + "; ".join(" <-> ".join(c) for c in found)


def test_imports_point_down_the_layers():
    found = upward(GRAPH)
    assert not found, "\n".join(found)


def test_each_layer_imports_only_what_it_may():
    """The cores import numpy, scipy and the solvers only; the design layers only the file readers
    of protocol; no node imports the other; nothing of the library imports casestudy."""
    found = forbidden(GRAPH)
    assert not found, "\n".join(found)


def test_protocol_readers_are_plain():
    """The modules a design layer loads to read a file import neither pydantic, msgpack nor Zenoh,
    and protocol imports nothing of the nodes."""
    bad = []
    for mod, imps in GRAPH.items():
        if not mod.startswith("protocol"):
            continue
        for line, target in imps:
            if target.split(".")[0] in ("controller_node", "actuator_node", "casestudy"):
                bad.append(f"{mod}:{line} imports {target}")
            if mod in PROTOCOL_PLAIN and target.split(".")[0] in HEAVY:
                bad.append(f"{mod}:{line} imports {target} (a file reader must stay plain)")
            if mod in PROTOCOL_PLAIN and target in MODULES and target not in PROTOCOL_PLAIN and target != "protocol":
                bad.append(f"{mod}:{line} imports {target}, which is not one of the plain modules")
    assert not bad, "\n".join(bad)


def test_the_layer_table_covers_every_module():
    """A new module lands in a layer (or the test would not check it)."""
    missing = [m for m in MODULES if m.split(".")[0] in RANKS and _rank(m) is None]
    assert not missing, missing


@pytest.mark.parametrize("package", ["controller_node", "actuator_node"])
def test_importing_a_node_library_loads_no_wire(package):
    """A notebook's ``import controller_node`` / ``import actuator_node`` loads no Zenoh, pydantic,
    msgpack or matplotlib, and not the other node (a fresh interpreter, so nothing is cached)."""
    other = {"controller_node": "actuator_node", "actuator_node": "controller_node"}[package]
    code = (f"import sys, {package}\n"
            f"bad = sorted({{m.split('.')[0] for m in sys.modules}} & set({sorted(HEAVY | {other})!r}))\n"
            f"print(','.join(bad))\n"
            f"missing = [n for n in {package}.__all__ if not hasattr({package}, n)]\n"
            f"print(','.join(missing))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    loaded, missing = (r.stdout.splitlines() + ["", ""])[:2]
    assert loaded == "", f"import {package} loads {loaded}"
    assert missing == "", f"{package}.__all__ names {missing}, which it does not define"


def test_the_checks_catch_a_circle_an_upward_import_and_a_forbidden_one():
    """The checks can fail: the real graph with one bad import added each time."""
    def plus(mod, target):
        g = {m: list(v) for m, v in GRAPH.items()}
        g[mod] = g[mod] + [(1, target)]
        return g

    g = plus("controller_node.core.sets.base", "controller_node.core.sets.polytope")  # polytope imports base
    assert any("controller_node.core.sets.base" in c and "controller_node.core.sets.polytope" in c for c in cycles(g))
    assert upward(plus("controller_node.core.model", "controller_node.cli.main"))
    assert upward(plus("actuator_node.core.model", "actuator_node.node.service"))
    assert any("may import only" in b for b in forbidden(plus("controller_node.core.loop", "protocol.messages")))
    assert any("meet only in protocol" in b for b in forbidden(plus("controller_node.cli.run", "actuator_node")))
    assert any("zenoh" in b for b in forbidden(plus("controller_node.design.build", "zenoh")))
    assert not cycles(GRAPH) and not upward(GRAPH) and not forbidden(GRAPH)
