"""The project's import graph from its source (ast only): modules, edges, cycles.

Every import counts, a function-local one too: a cycle that only resolves at run time is
still a cycle for the reader. Subpackage `__init__` modules are nodes; top-level package
`__init__`s are not (importing `skyline_sim.x` runs `skyline_sim/__init__.py`, which imports
nothing).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGES = (
    "skyline_gimbal",
    "skyline_common",
    "firmware_app",
    "skyline_sim",
    "skyline_tools",
    "offline_geometry",
    "bench",
)
# (importer's top package, imported top packages it must never reach)
LAYER_RULES = (
    ("skyline_common", PACKAGES),
    (
        "firmware_app",
        ("skyline_sim", "skyline_tools", "offline_geometry", "bench", "skyline_gimbal"),
    ),
    (
        "offline_geometry",
        ("firmware_app", "skyline_sim", "skyline_tools", "bench", "skyline_gimbal"),
    ),
    ("skyline_sim", ("skyline_tools", "offline_geometry", "bench", "skyline_gimbal")),
)


def _module_name(root: Path, path: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def build_graph(root: Path, packages=PACKAGES) -> dict[str, set[str]]:
    files: dict[str, Path] = {}
    for pkg in packages:
        for p in sorted((root / pkg).rglob("*.py")):
            if "__pycache__" not in p.parts:
                files[_module_name(root, p)] = p
    mods = set(files)

    def resolve(cur: str, node) -> set[str]:
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                parts = cur.split(".")
                if files[cur].name != "__init__.py":
                    parts = parts[:-1]
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" if base else a.name for a in node.names]
        hits = set()
        for n in names:
            while n and n not in mods:
                n = n.rpartition(".")[0]
            top_init = "." not in n and files.get(n, Path()).name == "__init__.py"
            if n and n != cur and not top_init:
                hits.add(n)
        return hits

    graph: dict[str, set[str]] = {}
    for m, p in files.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps |= resolve(m, node)
        graph[m] = {d for d in deps if d in mods}
    return graph


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for a, deps in graph.items():
        for top, banned in LAYER_RULES:
            if a.split(".")[0] == top:
                out += [f"{a} -> {b}" for b in deps if b.split(".")[0] in banned]
    return sorted(out)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out
