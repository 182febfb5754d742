"""Each pure core, imported alone in a fresh interpreter, loads none of the heavy I/O libraries.

A core is imported through its package's ``__init__``, so this also proves that no package
re-exports its adapters eagerly (e.g. ``wire/__init__`` the network layer, ``learner/__init__``
the scikit-learn estimator). One subprocess per module: ``sys.modules`` of a test process that
already imported everything proves nothing.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

# What a core must not load: the bus, the REST server, the database, the physics engine, and the
# fitting library (allowed only in the estimator that fits with it).
HEAVY = frozenset({"zenoh", "fastapi", "uvicorn", "sqlite3", "mujoco", "sklearn"})
ESTIMATOR_ONLY = frozenset({"sklearn"})

CORES = [
    "gateway.safety", "gateway.loop", "gateway.schedule", "gateway.commands", "gateway.trials",
    "assist.controller", "assist.arrival_delay", "assist.adaptive_pid", "assist.path_channel", "assist.model_intake", "assist.performance",
    "learner.gmr", "learner.gmr_query", "learner.time_reference", "learner.model_profile", "learner.interaction",
    "learner.demonstration", "learner.serialization", "learner.model_package",
    "clinic.state_machine", "clinic.telemetry", "clinic.tasks",
    "simulator.tasks", "simulator.people",
    "wire.messages", "wire.codec", "wire.state_batch", "wire.flags", "wire.keys", "wire.tasks",
    "wire.model_signing", "wire.map_codec", "wire.command", "wire.device_messages",
    "wire.model_messages", "wire.service_messages", "wire.decode_counters",
    # The role table imports without zenoh; expanding it into the router's ACL asks zenoh's own
    # KeyExpr whether two key expressions intersect (one definition of zenoh's semantics, not a
    # copy of it), which only the router and its tests do.
    "wire.acl",
    # Figures import matplotlib when drawn; the claims are numpy only.
    "rehab.report", "rehab.headroom_pattern",
    # The packages themselves: a core is always imported through them.
    "wire", "learner", "simulator", "gateway", "assist", "clinic", "rehab",
]  # fmt: skip

# The estimator fits with scikit-learn's GaussianMixture and follows its estimator contract.
ESTIMATORS = ["learner.impedance_model"]

_PROBE = (
    "import importlib, json, sys; importlib.import_module(sys.argv[1]); "
    "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))"
)


def loaded_by(module: str) -> set[str]:
    """The top-level packages a fresh interpreter holds after ``import module``."""
    done = subprocess.run(
        [sys.executable, "-c", _PROBE, module], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return set(json.loads(done.stdout))


@pytest.mark.parametrize("module", CORES)
def test_core_loads_nothing_heavy(module):
    assert loaded_by(module) & HEAVY == set()


@pytest.mark.parametrize("module", ESTIMATORS)
def test_estimator_loads_only_its_fitting_library(module):
    assert loaded_by(module) & HEAVY <= ESTIMATOR_ONLY


def test_tasks_and_people_do_not_import_mujoco():
    code = "import sys, simulator.tasks, simulator.people; sys.exit('mujoco' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# -- tests/unit itself: tests of pure cores only -----------------------------------------------
# Tests of adapters (disk, CLI, sockets, zenoh sessions) live in tests/adapters, MuJoCo physics and
# closed loops in tests/physics. What keeps this folder honest: what its files import, and which
# fixtures they take.
UNIT = Path(__file__).resolve().parent
ROOT = UNIT.parents[1]
UNIT_TESTS = sorted(UNIT.glob("test_*.py"))
#: What a unit test may not load, directly or through anything it imports (a lazy import inside a
#: test or fixture counts): the bus, the REST server and its client, the database, the physics.
NOT_IN_UNIT_TESTS = frozenset({"zenoh", "fastapi", "uvicorn", "starlette", "httpx", "sqlite3", "mujoco"})
#: What a unit test may not import itself: other processes, sockets, a database.
IO_MODULES = frozenset({"subprocess", "multiprocessing", "socket", "sqlite3"})
#: The fixtures that hand a test the disk.
DISK_FIXTURES = frozenset({"tmp_path", "tmp_path_factory", "tmpdir", "tmpdir_factory"})
#: This file's own probes start fresh interpreters: a purity proof needs one.
PROBES = frozenset({Path(__file__).name})

# Every unit test file's import statements, then the file itself, in one fresh interpreter. What
# is loaded only grows, so none loaded at the end means none loaded by any file alone; the first
# file after whose imports a library appears is the one that loaded it.
_UNIT_PROBE = """
import importlib, json, sys
root, unit, files = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
sys.path[:0] = [unit, root]
first = {}
for name, statements in files:
    for statement in statements:
        exec(statement, {})
    importlib.import_module("tests.unit." + name)
    for top in {m.split(".")[0] for m in sys.modules}:
        first.setdefault(top, name)
print(json.dumps(first))
"""


def _import_statements(tree: ast.AST) -> list[str]:
    return [ast.unparse(n) for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]


def test_unit_tests_load_no_bus_server_database_or_physics():
    files = [(p.stem, _import_statements(ast.parse(p.read_text(), str(p)))) for p in UNIT_TESTS]
    done = subprocess.run([sys.executable, "-c", _UNIT_PROBE, str(ROOT), str(UNIT), json.dumps(files)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
    assert done.returncode == 0, done.stderr
    first = json.loads(done.stdout)
    assert {lib: first[lib] for lib in NOT_IN_UNIT_TESTS & set(first)} == {}


def _disk_and_processes(path: Path) -> set[str]:
    """The disk fixtures ``path`` takes and the process/socket modules it imports itself."""
    tree = ast.parse(path.read_text(), str(path))
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    arguments = {a.arg for node in ast.walk(tree) if isinstance(node, ast.arguments)
                 for a in node.posonlyargs + node.args + node.kwonlyargs}  # fmt: skip
    return (arguments & DISK_FIXTURES) | (set() if path.name in PROBES else imported & IO_MODULES)


def test_unit_tests_take_no_disk_and_start_no_process():
    found = {p.name: _disk_and_processes(p) for p in UNIT_TESTS}
    assert {name: what for name, what in found.items() if what} == {}
