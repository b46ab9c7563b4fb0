"""Package hygiene, read from the source (AST), not from what happens to be imported.

- The ground truth must share no light, Fresnel or shading code with the model's renderer
  (DESIGN.md "Ground truth and honesty"): no module of ``disco_core/simulate/`` imports
  ``disco_core.render``, at any level, directly or through the modules it imports.
- The light and camera specifications (``disco_core/specs/``) are neutral ground: they import
  neither ``simulate`` nor ``render``.
- Data flows one way (DESIGN.md "The pipeline"): the graph of module-level imports between the
  subpackages of ``disco_core`` has no cycle. Imports inside functions (lazy, on demand) are not
  part of that graph.
"""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import disco_core

ROOT = Path(disco_core.__file__).resolve().parent
PKG = "disco_core"


def _module_name(path: Path) -> tuple[str, bool]:
    """``(dotted name, is a package __init__)`` of a file under ROOT."""
    parts = (PKG,) + path.relative_to(ROOT).with_suffix("").parts
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def _modules() -> dict[str, tuple[Path, bool]]:
    return {name: (p, is_pkg) for p in sorted(ROOT.rglob("*.py")) for name, is_pkg in [_module_name(p)]}


def _statements(tree: ast.Module, module_level: bool):
    """Import statements: all of them, or only those run when the module is imported (not inside a
    function body; class bodies, if/try/with blocks included)."""
    if not module_level:
        yield from (n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)))
        return
    todo = list(tree.body)
    while todo:
        n = todo.pop()
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            yield n
        elif isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        else:
            todo.extend(c for c in ast.iter_child_nodes(n) if isinstance(c, ast.stmt))


def _targets(name: str, is_pkg: bool, tree: ast.Module, module_level: bool) -> set[tuple[str, int]]:
    """``(imported dotted name, line)`` of every disco_core import; relative imports resolved. For
    ``from X import a`` both ``X`` and ``X.a`` are listed (``a`` may be a submodule)."""
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out = set()
    for s in _statements(tree, module_level):
        if isinstance(s, ast.Import):
            out |= {(a.name, s.lineno) for a in s.names}
            continue
        if s.level:
            up = base[:len(base) - (s.level - 1)]
            mod = ".".join(up + ([s.module] if s.module else []))
        else:
            mod = s.module or ""
        out.add((mod, s.lineno))
        out |= {(f"{mod}.{a.name}", s.lineno) for a in s.names}
    return {(t, line) for t, line in out if t == PKG or t.startswith(PKG + ".")}


def _graph(module_level: bool) -> dict[str, set[tuple[str, int]]]:
    mods = _modules()
    return {name: _targets(name, is_pkg, ast.parse(p.read_text(encoding="utf-8"), str(p)), module_level)
            for name, (p, is_pkg) in mods.items()}


def _sub(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def _closure(graph: dict, start: str) -> set[str]:
    """Modules reached from ``start`` through module-level imports (names that are modules only)."""
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        for t, _ in graph.get(m, ()):
            if t in graph and t not in seen:
                seen.add(t)
                todo.append(t)
    return seen


def test_the_import_scanner_resolves_relative_imports():
    tree = ast.parse("from ..render.lights import x\nfrom . import effects\nimport disco_core.specs\n"
                     "def f():\n    from ..render import relight\n")
    mod_level = {t for t, _ in _targets("disco_core.simulate.foo", False, tree, True)}
    assert {"disco_core.render.lights", "disco_core.simulate.effects", "disco_core.specs"} <= mod_level
    assert "disco_core.render" not in mod_level
    every = {t for t, _ in _targets("disco_core.simulate.foo", False, tree, False)}
    assert "disco_core.render.relight" in every
    pkg = {t for t, _ in _targets("disco_core.simulate", True, ast.parse("from .scene import Scene"), True)}
    assert "disco_core.simulate.scene" in pkg


def test_simulate_never_imports_render():
    graph = _graph(module_level=False)
    bad = sorted(f"{m}:{line} imports {t}" for m, ts in graph.items() if _sub(m) == "simulate"
                 for t, line in ts if _sub(t) == "render")
    assert not bad, "the ground truth must not use the model renderer's code:\n" + "\n".join(bad)
    module_graph = _graph(module_level=True)
    reached = sorted({f"{m} reaches {t}" for m in module_graph if _sub(m) == "simulate"
                      for t in _closure(module_graph, m) if _sub(t) == "render"})
    assert not reached, "\n".join(reached)


def test_specs_import_neither_simulate_nor_render():
    graph = _graph(module_level=False)
    specs = [m for m in graph if _sub(m) == "specs"]
    assert "disco_core.specs.lights" in specs and "disco_core.specs.cameras" in specs
    bad = sorted(f"{m}:{line} imports {t}" for m in specs for t, line in graph[m] if _sub(t) in ("simulate", "render"))
    assert not bad, "\n".join(bad)


def _find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph as a list of nodes (first = last), or None."""
    colour: dict[str, int] = defaultdict(int)  # 0 new, 1 on the stack, 2 done
    stack: list[str] = []

    def visit(u):
        colour[u] = 1
        stack.append(u)
        for v in sorted(edges.get(u, ())):
            if colour[v] == 1:
                return stack[stack.index(v):] + [v]
            if colour[v] == 0:
                c = visit(v)
                if c:
                    return c
        stack.pop()
        colour[u] = 2
        return None

    for u in sorted(edges):
        if colour[u] == 0:
            c = visit(u)
            if c:
                return c
    return None


def test_find_cycle_finds_a_cycle():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_subpackages_have_no_import_cycle():
    graph = _graph(module_level=True)
    subs = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    assert {"geometry", "optics", "specs", "simulate", "render", "process", "model"} <= subs
    edges: dict[str, set[str]] = defaultdict(set)
    where: dict[tuple[str, str], list[str]] = defaultdict(list)
    for m, ts in graph.items():
        a = _sub(m)
        for t, line in ts:
            b = _sub(t)
            if a in subs and b in subs and a != b:
                edges[a].add(b)
                where[(a, b)].append(f"{m}:{line}")
    cycle = _find_cycle(edges)
    if cycle:
        detail = "\n".join(f"  {a} -> {b}: {', '.join(sorted(set(where[(a, b)]))[:6])}"
                           for a, b in zip(cycle, cycle[1:]))
        raise AssertionError(f"import cycle between subpackages {' -> '.join(cycle)}:\n{detail}")
