"""The package's architecture holds: layers by import-linter, no import cycles, no private imports.

The contracts live in ``[tool.importlinter]`` of pyproject.toml (`make lint` runs them too).
The two AST checks below read every import of the package, function-local ones included,
so they fail on a cycle that import-linter's layer contract would only see as a layer breach.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "hairfield"


def _modules() -> dict[str, Path]:
    out = {}
    for p in PACKAGE.rglob("*.py"):
        name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
        out[name.removesuffix(".__init__")] = p
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    ids: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            ids.update(id(sub) for sub in ast.walk(node))
    return ids


def _imports(path: Path, name: str, modules: dict[str, Path]):
    """Yield (imported module, imported name or None, type-checking only) for every import in a file."""
    tree = ast.parse(path.read_text())
    tc = _type_checking_nodes(tree)
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:
                full = f"{mod}.{alias.name}"
                if full in modules:
                    yield full, None, id(node) in tc
                else:
                    yield mod, alias.name, id(node) in tc
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, id(node) in tc


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        for mod, _, type_only in _imports(path, name, modules):
            if mod in modules and mod != name and not type_only:
                graph[name].add(mod)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles_between_modules():
    # runtime imports only, module-level and function-local alike (TYPE_CHECKING blocks excluded)
    assert _cycles(_graph()) == []


def test_no_private_name_is_imported_from_another_module():
    modules = _modules()
    files = list(modules.items()) + [(f"validation.{p.stem}", p) for p in (ROOT / "validation").glob("*.py")]
    bad = []
    for name, path in files:
        for mod, attr, _ in _imports(path, name, modules):
            if mod.startswith("hairfield") and attr and attr.startswith("_") and not attr.startswith("__"):
                bad.append(f"{path.relative_to(ROOT)}: from {mod} import {attr}")
    assert bad == []


def test_import_linter_contracts_hold():
    exe = Path(sys.executable).with_name("lint-imports")
    assert exe.exists(), "lint-imports not found: install the dev extra (make venv)"
    r = subprocess.run([str(exe), "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def test_package_root_stays_light():
    code = ("import sys, hairfield; heavy = ('numba', 'gmsh', 'dolfinx', 'matplotlib', 'igl', 'fmm3dpy', 'scipy'); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"
