"""A SIGTERM to the learner in the middle of a real fit (issue 12): the process ends without
waiting for the fit and stores nothing of it; every earlier version and recording is intact.

A real learner process on the real router; its data directory is a real folder holding a
promoted version and 40 door demonstrations (64,000 samples: a fit of minutes here, so the
SIGTERM, sent once the job says it is fitting, lands inside it whatever the host's load). A
learner whose training worker is joined at exit (a ThreadPoolExecutor's is) waits for the fit
and then writes its version: this test then fails on the version, or on the SIGKILL the wait
ends with."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from learner.recording import RecordedTrial, RecordingStore
from learner.registry import ModelRegistry
from learner.synthetic import door_demonstrations
from tests.integration.conftest import door_package, wait_for
from wire import Keys
from wire.rpc import call
from wire.tasks import HAND_DAMPING_N_S_M, HAND_STIFFNESS_N_M

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

KEYS = Keys("rehab")
N_TRIALS = 40
EXIT_WAIT_S = 60.0  # generous: the figure is printed, not asserted


def store_door_demonstrations(folder, n: int) -> list[str]:
    store, uids = RecordingStore(folder), []
    for i, demo in enumerate(door_demonstrations(n_trials=n, seed=5, stiffness_n_m=HAND_STIFFNESS_N_M,
                                                 damping_n_s_m=HAND_DAMPING_N_S_M)):  # fmt: skip
        k = demo.time_s.size

        def on_x(values):  # the device's three axes; the door moves along x
            out = np.zeros((k, 3))
            out[:, 0] = np.asarray(values).reshape(k, -1)[:, 0]
            return out

        uid = f"hd2-1-{i + 1}-{1_765_000_000_000 + i}"
        store.save(RecordedTrial(uid, "door", "hd2-1", "s-1", np.arange(k), demo.time_s,
                                 on_x(demo.position_m), on_x(demo.velocity_m_s),
                                 on_x(demo.acceleration_m_s2), on_x(demo.force_n), np.zeros((k, 3))))  # fmt: skip
        uids.append(uid)
    return uids


def test_a_sigterm_during_a_fit_ends_the_learner_and_stores_nothing_of_it(start_service, zsession, tmp_path):
    data = tmp_path / "learner"
    registry = ModelRegistry(data / "models")
    earlier = registry.add(door_package(0))
    registry.promote("door", earlier.version_id)
    uids = store_door_demonstrations(data / "trials", N_TRIALS)
    recordings = {p.name: p.read_bytes() for p in (data / "trials").glob("*.npz")}

    learner = start_service("learner", "--data", str(data), name="learner")
    wait_for(lambda: not learner.alive() or learner_answers(zsession), 60, what="the learner")
    assert learner.alive(), learner.output()
    job = call(zsession, KEYS.learner_control, "train",
               {"task": "door", "trial_uids": uids, "promote": True}, 10.0)  # fmt: skip
    fitting = wait_for(lambda: (j := call(zsession, KEYS.learner_control, "job", {"job_id": job["job_id"]}, 5.0))
                       ["progress"] >= 0.2 and j, 120, what="the job to be fitting")  # fmt: skip
    assert fitting["state"] == "running" and fitting["progress"] < 0.9, fitting  # inside the fit

    t_term = time.monotonic()
    code = learner.stop(signal.SIGTERM, timeout_s=EXIT_WAIT_S)  # SIGKILL if it is not gone by then
    gone_s = time.monotonic() - t_term
    print(f"\nlearner SIGTERMed during a fit (the job said {fitting['message']!r}): exit code "
          f"{code}, gone {gone_s:.2f} s after the signal")  # fmt: skip
    assert code == 0, f"not ended by the SIGTERM (exit code {code})\n{learner.output()[-3000:]}"

    # nothing of the fit stored; what was there before is whole
    assert [v.version_id for v in registry.list("door")] == [earlier.version_id]
    assert registry.current("door").version_id == earlier.version_id
    registry.package_bytes("door", earlier.version_id)
    folder = data / "models" / "versions" / "door"
    assert sorted(p.name for p in folder.iterdir()) == [f"{earlier.version_id}.json",
                                                        f"{earlier.version_id}.pkg"]
    assert not [p for p in data.rglob("*.tmp")]
    assert {p.name: p.read_bytes() for p in (data / "trials").glob("*.npz")} == recordings


def learner_answers(session) -> bool:
    try:
        call(session, KEYS.learner_control, "versions", {"task": "door"}, 2.0)
        return True
    except Exception:  # noqa: BLE001 - not up yet
        return False
