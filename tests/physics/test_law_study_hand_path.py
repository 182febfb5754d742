"""The offline law study through the gateway's safety (rehab.law_study + rehab.hand_path), on
MuJoCo: with no loss it is today's study (the command a period late) but for the first
re-engage ramp; with outages the trips are counted as the gateway counts them and cost assist."""

import numpy as np
import pytest

from assist.adaptive_pid import AdaptivePidSettings
from rehab import law_study
from rehab.hand_path import NO_LOSS, LinkLoss
from wire import StateFlags

SEED = 2503  # the quick demo's cake patient-2


@pytest.fixture(scope="module")
def cake():
    task, prepared, _, profile, _ = law_study.fit_model("cake", law_study.QUICK["cake"])
    return task, prepared, profile


def _trial(cake, loss, settings=AdaptivePidSettings()):
    task, prepared, profile = cake
    rec, perf, flags = law_study.run_trial(task, prepared, "patient-2", SEED, True, settings, loss=loss)
    return rec, flags, law_study._entry(rec, perf, profile, "patient-2", True, "adaptive", None, flags)


def test_without_loss_the_gateway_path_is_the_direct_one_but_for_the_first_reengage(cake):
    _, none, d = _trial(cake, None)
    _, _, g = _trial(cake, NO_LOSS)
    assert none is None
    assert d["completed"] and g["completed"] and g["watchdog_trips"] == 0
    # the trial's first command ramps in over reengage_time_s: a few ms of assist, nothing more
    assert g["completion_time_s"] == pytest.approx(d["completion_time_s"], abs=0.02)
    assert g["mean_assist_n"] == pytest.approx(d["mean_assist_n"], rel=0.02)
    assert g["patient_share"] == pytest.approx(d["patient_share"], abs=0.002)


def test_outages_cost_trips_counted_as_the_gateway_counts_them_and_assist(cake):
    rec, flags, lossy = _trial(cake, LinkLoss(outages_per_s=10.0))
    assert lossy["watchdog_trips"] > 10
    assert lossy["watchdog_trips"] <= len(LinkLoss(outages_per_s=10.0).outages(rec.time_s.size / 1000.0, SEED))
    # withheld while the watchdog acts: the assist at the hand is ramped toward zero there
    tripped = (flags & int(StateFlags.WATCHDOG_TRIPPED)) != 0
    assist = np.linalg.norm(rec.assist_force_n, axis=1)
    assert assist[tripped].mean() < 0.5 * assist[~tripped].mean()
