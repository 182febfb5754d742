"""The packages depend on each other one way only, as drawn in docs/ARCHITECTURE.md.

Every ``import`` of every module (top level or inside a function: a lazy import is still a
dependency) is read with ``ast`` and mapped to the package it names; an import that the table
below does not allow fails, naming the file and the line. The table itself must be a DAG, so
no cycle between packages can pass.
"""

from __future__ import annotations

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# The process-lifecycle helper (SIGTERM/SIGINT -> an Event) that every service's main.py uses; a
# unit of its own, below the services, although it sits in the rehab package.
LIFECYCLE = "rehab.lifecycle"

#: What each unit may import (besides itself). The drawing in docs/ARCHITECTURE.md is this table.
ALLOWED: dict[str, frozenset[str]] = {
    "wire": frozenset(),
    LIFECYCLE: frozenset(),
    "learner": frozenset({"wire", LIFECYCLE}),
    "simulator": frozenset({"learner", "wire"}),
    "assist": frozenset({"learner", "wire", LIFECYCLE}),
    "gateway": frozenset({"simulator", "wire", LIFECYCLE}),
    "clinic": frozenset({"wire", LIFECYCLE}),
    "rehab": frozenset({"assist", "clinic", "gateway", "learner", "simulator", "wire", LIFECYCLE}),
}
PACKAGES = ("wire", "learner", "simulator", "assist", "gateway", "clinic", "rehab")


def unit_of(module: str) -> str | None:
    """The unit a dotted module name belongs to (None: not one of ours)."""
    if module == LIFECYCLE or module.startswith(LIFECYCLE + "."):
        return LIFECYCLE
    top = module.split(".")[0]
    return top if top in PACKAGES else None


def imported_modules(tree: ast.AST, package: str):
    """``(line, dotted module)`` of every import in ``tree`` (relative ones resolved)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: inside this package
                base = package + ("." + base if base else "")
            for alias in node.names:
                # ``from rehab import lifecycle`` imports the submodule rehab.lifecycle
                sub = f"{base}.{alias.name}"
                yield node.lineno, sub if unit_of(sub) == LIFECYCLE else base


def violations() -> list[str]:
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            unit = LIFECYCLE if path == ROOT / "rehab" / "lifecycle.py" else package
            for line, module in imported_modules(ast.parse(path.read_text(), str(path)), package):
                target = unit_of(module)
                if target is not None and target != unit and target not in ALLOWED[unit]:
                    found.append(f"{path.relative_to(ROOT)}:{line}: {unit} imports {module} ({target})")
    return found


def test_every_import_goes_the_allowed_way():
    assert violations() == []


def test_the_allowed_directions_have_no_cycle():
    try:
        order = list(TopologicalSorter({u: set(deps) for u, deps in ALLOWED.items()}).static_order())
    except CycleError as exc:  # pragma: no cover - the table is wrong
        pytest.fail(f"the dependency table has a cycle: {exc.args[1]}")
    assert order[:2] in (["wire", LIFECYCLE], [LIFECYCLE, "wire"]) and order[-1] == "rehab"


def test_every_package_is_placed():
    on_disk = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests"}
    assert on_disk == set(PACKAGES)


@pytest.mark.parametrize("package", ["wire", "learner", "simulator"])
def test_lazy_re_exports_stay_inside_their_package(package):
    """The ``_LAZY`` name -> module maps of the package ``__init__`` files are imports too."""
    tree = ast.parse((ROOT / package / "__init__.py").read_text())
    lazy = next(node.value for node in tree.body if isinstance(node, ast.Assign)
                and any(getattr(t, "id", "") == "_LAZY" for t in node.targets))  # fmt: skip
    modules = {value.value for value in lazy.values}
    assert modules and all(unit_of(m) == package for m in modules), modules


def test_the_check_sees_a_wrong_way_import():
    tree = ast.parse("def f():\n    from gateway.loop import GatewayCore\nimport wire\nfrom . import gmr\n")
    assert sorted(imported_modules(tree, "learner")) == [(2, "gateway.loop"), (3, "wire"), (4, "learner")]
    assert unit_of("gateway.loop") not in ALLOWED["learner"]
    assert list(imported_modules(ast.parse("from rehab import lifecycle"), "gateway")) == [(1, LIFECYCLE)]
