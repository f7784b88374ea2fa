"""The import walls (issue 13): each package imports only what sits below it,
and private names stay in their module. Read from the source with ``ast``, so
an import inside a function counts as much as one at the top."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: package -> the project packages it may import (itself included)
ALLOWED = {
    "mapping": ("mapping",),
    # the stub reads its --signing-key with the service's one reader (a leaf)
    "sitl_stub": ("sitl_stub", "service.signing"),
    "service.navigation": ("service.navigation",),
    "service.planning": ("service.planning", "service.conventions", "service.geodesy"),
    "service.guidance": ("service.guidance", "service.planning", "service.conventions"),
    # leaves: the MAVLink conventions, the geodesy, MAVLink signing
    "service.conventions": ("service.conventions",),
    "service.geodesy": ("service.geodesy",),
    "service.signing": ("service.signing",),
}
PROJECT = ("mapping", "sitl_stub", "service")


def _modules():
    for top in PROJECT:
        for p in sorted((ROOT / top).rglob("*.py")):
            parts = p.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join(parts), p


def _imports(mod: str, path: Path):
    """(imported module, names) for every import in ``path``, relative ones resolved."""
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, ()
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            yield base, tuple(a.name for a in node.names)


def _package(mod: str):
    best = None
    for pk in ALLOWED:
        if (mod == pk or mod.startswith(pk + ".")) and (best is None or len(pk) > len(best)):
            best = pk
    return best


def _inside(name: str, pk: str) -> bool:
    return name == pk or name.startswith(pk + ".")


CASES = [(m, p) for m, p in _modules() if _package(m) is not None]


@pytest.mark.parametrize("mod,path", CASES, ids=[m for m, _ in CASES])
def test_a_package_imports_only_what_sits_below_it(mod, path):
    allowed = ALLOWED[_package(mod)]
    crossing = sorted({name for name, _ in _imports(mod, path)
                       if name.split(".")[0] in PROJECT and not any(_inside(name, a) for a in allowed)})
    assert not crossing, f"{mod} imports {crossing} (allowed: {allowed})"


def test_no_module_imports_another_modules_private_names():
    found = []
    for mod, path in _modules():
        for name, names in _imports(mod, path):
            if name.split(".")[0] not in PROJECT:
                continue
            found += [f"{mod}: from {name} import {n}" for n in names if n.startswith("_") and not n.startswith("__")]
    assert not found, found


def test_the_walls_are_read_from_real_modules():
    # the test above cannot pass by finding nothing
    mods = dict(_modules())
    assert {"mapping.obstacle_map", "sitl_stub.autopilot", "service.planning.dubins",
            "service.guidance.core"} <= set(mods)
    names = {n for n, _ in _imports("service.guidance.core", mods["service.guidance.core"])}
    assert "service.guidance.gate" in names and "service.planning.avoid" in names


PURE_AND_APP = ("service/guidance", "service/planning", "service/navigation", "mapping", "service/app.py",
                "service/planner_worker.py")


def test_imports_sit_at_module_top_in_the_core_and_the_app():
    """No import inside a function in the pure packages or the app: what a
    module depends on is read off its top (the shell's lazy imports of heavy
    optional libraries, e.g. matplotlib for plots, stay where they are)."""
    root = Path(__file__).resolve().parent.parent
    found = []
    for entry in PURE_AND_APP:
        target = root / entry
        for p in sorted(target.rglob("*.py") if target.is_dir() else [target]):
            tree = ast.parse(p.read_text())
            for fn in ast.walk(tree):
                if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    found += [f"{p.relative_to(root)}:{n.lineno}: {ast.unparse(n)}" for n in ast.walk(fn)
                              if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert not found, found
