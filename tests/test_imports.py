"""The package's import graph, walked with ``ast`` over every module of ``envmap_jax``.

Layering rules (the project's): no import cycle between modules; no ``from .x import _y``
of a private name across modules; no import of ``envmap_jax`` inside a function (an
import placed there hides a cycle), ``cli/`` included (``envmap_jax/__init__`` imports every
stage, so a lazy import there saved no start-up time). Optional heavy third-party packages
may still be imported inside functions: only imports of the package itself are checked.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "envmap_jax"
PACKAGE = "envmap_jax"


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


MODULES = _modules()


def _resolve(module: str, path: Path, node: ast.ImportFrom) -> str | None:
    """Absolute name of the module an ``ImportFrom`` reads from (None: not the package)."""
    if node.level == 0:
        return node.module if node.module and node.module.split(".")[0] == PACKAGE else None
    base = module.split(".")
    if path.name != "__init__.py":
        base = base[:-1]  # a module's package
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


class _Import:
    def __init__(self, target: str, names: list[str], lineno: int, in_function: bool):
        self.target, self.names, self.lineno, self.in_function = target, names, lineno, in_function


def _imports(module: str, path: Path) -> list[_Import]:
    """Every import of the package in ``module``, with whether it sits inside a function."""
    tree = ast.parse(path.read_text(), str(path))
    out: list[_Import] = []

    def visit(node, in_function: bool):
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.ImportFrom):
                target = _resolve(module, path, child)
                if target is not None:
                    names = [a.name for a in child.names]
                    # ``from . import x`` imports the submodule x.
                    subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES]
                    if subs:
                        out.extend(_Import(s, [], child.lineno, in_function) for s in subs)
                    else:
                        out.append(_Import(target, names, child.lineno, in_function))
            elif isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.split(".")[0] == PACKAGE:
                        out.append(_Import(a.name, [], child.lineno, in_function))
            visit(child, inside)

    visit(tree, False)
    return out


IMPORTS = {m: _imports(m, p) for m, p in MODULES.items()}


def _where(module: str, imp: _Import) -> str:
    return f"{MODULES[module].relative_to(ROOT.parent)}:{imp.lineno}"


def _graph() -> dict[str, set[str]]:
    """Module -> the modules it imports at import time (function-level imports excluded;
    importing ``a.b`` also runs the package ``a``'s ``__init__``)."""
    g: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, imps in IMPORTS.items():
        for imp in imps:
            if imp.in_function or imp.target not in MODULES:
                continue
            if imp.target != m:
                g[m].add(imp.target)
    return g


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
            if w not in index:
                strong(w)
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

    for v in sorted(g):
        if v not in index:
            strong(v)
    return out


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def test_the_walk_sees_the_package():
    # The walk itself: it finds the stages and their imports (a walk that saw nothing
    # would pass every rule below).
    assert {"envmap_jax.maps.cubemap", "envmap_jax.inverse.pipeline", "envmap_jax.cli._fit"} <= set(MODULES)
    assert "envmap_jax.inverse.operator" in _graph()["envmap_jax.inverse.problem"]
    fake = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(fake) == [["a", "b", "c"]]


def test_no_import_cycles():
    g = _graph()
    # A package's __init__ importing its own submodules is the re-export, not a cycle:
    # drop the edges from a package to the modules inside it.
    for m in list(g):
        if _is_package(m):
            g[m] = {t for t in g[m] if not t.startswith(m + ".")}
    cycles = _cycles(g)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_no_private_names_across_modules():
    bad = []
    for m, imps in IMPORTS.items():
        for imp in imps:
            if imp.target == m:
                continue
            for n in imp.names:
                if n.startswith("_") and not n.startswith("__"):
                    bad.append(f"{_where(m, imp)} imports {n} from {imp.target}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_no_private_module_attributes_across_modules():
    # ``from ..maps import cubemap as _cube`` then ``_cube._private(...)``: the same rule.
    bad = []
    for m, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                target = _resolve(m, path, node)
                if target is None:
                    continue
                for a in node.names:
                    if f"{target}.{a.name}" in MODULES:
                        aliases[a.asname or a.name] = f"{target}.{a.name}"
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{path.relative_to(ROOT.parent)}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


@pytest.mark.parametrize("stage", ["maps", "lighting", "render", "inverse", "testing", "cli", "root"])
def test_no_package_imports_inside_functions(stage):
    bad = []
    for m, imps in IMPORTS.items():
        parts = m.split(".")
        where = parts[1] if len(parts) > 2 or (len(parts) == 2 and _is_package(m)) else "root"
        if where != stage:
            continue
        for imp in imps:
            if imp.in_function:
                bad.append(f"{_where(m, imp)} imports {imp.target} inside a function")
    assert not bad, "imports of envmap_jax inside functions (they hide cycles):\n" + "\n".join(bad)


def test_stages_import_only_lower_stages():
    # errors is the leaf; io reads and writes maps, so it sits just above maps.
    order = {"errors": 0, "maps": 1, "io": 1.5, "lighting": 2, "render": 3, "inverse": 4, "testing": 5}
    bad = []
    for m, imps in IMPORTS.items():
        parts = m.split(".")
        if len(parts) < 2 or parts[1] not in order:
            continue
        for imp in imps:
            if imp.in_function:
                continue
            tparts = imp.target.split(".")
            if len(tparts) < 2 or tparts[1] not in order:
                continue
            if order[tparts[1]] > order[parts[1]]:
                bad.append(f"{_where(m, imp)}: {parts[1]} imports {imp.target}")
    assert not bad, "a stage imports a higher one:\n" + "\n".join(bad)
