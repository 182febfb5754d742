"""Each pure core, imported alone in a fresh interpreter, loads none of the heavy I/O libraries.

A core is imported through its package's ``__init__``, so this also proves that no package
re-exports its adapters eagerly (e.g. ``wire/__init__`` the network layer, ``learner/__init__``
the scikit-learn estimator). One subprocess per module: ``sys.modules`` of a test process that
already imported everything proves nothing.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# What a core must not load: the bus, the REST server, the database, the physics engine, and the
# fitting library (allowed only in the estimator that fits with it).
HEAVY = frozenset({"zenoh", "fastapi", "uvicorn", "sqlite3", "mujoco", "sklearn"})
ESTIMATOR_ONLY = frozenset({"sklearn"})

CORES = [
    "gateway.safety", "gateway.loop", "gateway.schedule", "gateway.commands", "gateway.trials",
    "assist.controller", "assist.arrival_delay", "assist.adaptive_pid", "assist.model_intake", "assist.performance",
    "learner.gmr", "learner.gmr_query", "learner.time_reference", "learner.interaction",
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
    "rehab.report",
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
