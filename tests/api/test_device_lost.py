"""Issue 12: trials whose device was lost. The pure decision (``reconcile_trial``) and the
service applying it over the FakeBus (no threads relied upon: ``reconcile_trials(now_s)``)."""

from __future__ import annotations

import pytest

from clinic import state_machine as sm
from clinic.db import Database
from clinic.fake_bus import FakeBus
from clinic.service import SessionService

R = sm.Reconciliation
DEADLINE = 30.0


def status(trial_id: int, uptime_s: float, at_s: float) -> sm.StatusSample:
    return sm.StatusSample(trial_id=trial_id, uptime_s=uptime_s, at_s=at_s)


# The gateway started at t=0 (uptime = t); the trial (device #3) started at t=100.
BEFORE = status(3, 149.5, 149.5)


def decide(history, now_s=200.0, since_s=100.0, device_trial_id=3, **kw):
    return sm.reconcile_trial(device_trial_id, since_s, history, now_s, DEADLINE, **kw)


def test_no_history_or_no_loss_keeps():
    assert decide(None) is R.KEEP
    assert decide(sm.DeviceHistory(online=True)) is R.KEEP


def test_loss_before_the_trial_started_is_ignored():
    history = sm.DeviceHistory(online=True, lost_at_s=50.0, regained_at_s=60.0,
                               before=status(0, 49.0, 49.0), after=status(3, 5.0, 200.0))
    assert decide(history) is R.KEEP


def test_blip_same_process_still_running_the_trial_is_kept():
    history = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=151.0, before=BEFORE,
                               after=status(3, 151.5, 151.5))
    assert decide(history, now_s=152.0) is R.BLIP
    assert decide(history, now_s=152.0 + DEADLINE * 10) is R.BLIP  # no deadline once confirmed
    # the caller then reconciles from the blip on: nothing left to decide
    assert decide(history, now_s=400.0, since_s=150.0) is R.KEEP


def test_blip_then_the_trial_ends_normally_is_not_device_lost():
    """After a confirmed blip the status says 0 when the trial ends: its trial_ended decides."""
    history = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=151.0, before=BEFORE,
                               after=status(0, 190.0, 190.0))
    assert decide(history, since_s=150.0) is R.KEEP


def test_restarted_gateway_is_device_lost():
    history = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=153.0, before=BEFORE,
                               after=status(0, 1.0, 153.5))
    assert decide(history, now_s=153.6) is R.DEVICE_LOST


def test_restarted_gateway_already_running_a_trial_with_the_same_number_is_device_lost():
    history = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=153.0, before=BEFORE,
                               after=status(3, 20.0, 172.5))
    assert decide(history) is R.DEVICE_LOST


def test_same_process_reporting_another_trial_is_device_lost_after_a_grace():
    history = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=151.0, before=BEFORE,
                               after=status(0, 151.5, 151.5))
    assert decide(history, now_s=151.6, end_grace_s=5.0) is R.KEEP  # its end may be on its way
    assert decide(history, now_s=156.5, end_grace_s=5.0) is R.DEVICE_LOST


def test_back_but_no_status_yet_waits():
    history = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=151.0, before=BEFORE)
    assert decide(history, now_s=152.0) is R.KEEP
    stale = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=151.0, before=BEFORE,
                             after=status(3, 149.9, 149.9))  # received before it came back
    assert decide(stale, now_s=152.0) is R.KEEP


def test_not_back_is_interrupted_at_the_deadline_only():
    history = sm.DeviceHistory(online=False, lost_at_s=150.0, before=BEFORE)
    assert decide(history, now_s=150.0 + DEADLINE - 0.1) is R.KEEP
    assert decide(history, now_s=150.0 + DEADLINE) is R.INTERRUPTED
    back_silent = sm.DeviceHistory(online=True, lost_at_s=150.0, regained_at_s=151.0, before=BEFORE)
    assert decide(back_silent, now_s=150.0 + DEADLINE) is R.INTERRUPTED


def test_gateway_restarted_compares_estimated_process_starts():
    assert not sm.gateway_restarted(None, status(0, 1.0, 10.0))
    assert not sm.gateway_restarted(status(1, 5.0, 5.0), status(1, 25.0, 25.1))
    assert sm.gateway_restarted(status(1, 5.0, 5.0), status(0, 0.5, 7.0))


# ------------------------------------------------------------------------- the service
class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def svc():
    bus, clock = FakeBus(), Clock()
    db = Database(":memory:")
    db.migrate()
    service = SessionService(db, bus, min_demonstrations=1, monotonic=clock,
                             device_lost_deadline_s=DEADLINE, reconcile_every_s=3600.0)
    service.register("patient", "P-001", None)
    service.register("therapist", "T-001", None)
    session = service.create_session({"task": "door", "patient_id": "P-001",
                                      "therapist_id": "T-001", "device_id": "sim-1"})
    yield service, bus, clock, session["session_id"]
    service.close()
    db.close()


def start(service, sid, kind=sm.TrialKind.DEMONSTRATION):
    return service.start_trial(sid, kind, {"person": "therapist"})


def test_service_restarted_device_ends_trial_device_lost_and_session_goes_on(svc):
    service, bus, clock, sid = svc
    trial = start(service, sid)
    n = trial["device_trial_id"]
    clock.t += 10
    bus.set_history("sim-1", sm.DeviceHistory(online=False, lost_at_s=clock.t,
                                              before=status(n, 50.0, clock.t - 0.2)))
    assert service.reconcile_trials(clock.t + 1) == {trial["trial_id"]: R.KEEP}
    bus.restart_device("sim-1")
    bus.set_history("sim-1", sm.DeviceHistory(online=True, lost_at_s=clock.t, regained_at_s=clock.t + 2,
                                              before=status(n, 50.0, clock.t - 0.2),
                                              after=status(0, 0.8, clock.t + 2.5)))
    assert service.reconcile_trials(clock.t + 3) == {trial["trial_id"]: R.DEVICE_LOST}
    ended = service.trial(trial["trial_id"])
    assert ended["status"] == "aborted" and ended["reason"] == "device_lost"
    assert ended["metrics"]["end_reason"] == "device_lost"
    assert ended["recording_accepted"] is False
    assert service.reconcile_trials(clock.t + 4) == {}
    clock.t += 5
    again = start(service, sid)
    assert again["status"] == "running"
    assert service.reconcile_trials(clock.t + 1) == {again["trial_id"]: R.KEEP}  # old loss ignored
    bus.finish_trial(again["trial_id"])
    service.drain()
    assert service.trial(again["trial_id"])["status"] == "finished"


def test_service_device_not_back_ends_trial_interrupted(svc):
    service, bus, clock, sid = svc
    trial = start(service, sid)
    lost = clock.t + 1
    bus.set_history("sim-1", sm.DeviceHistory(online=False, lost_at_s=lost,
                                              before=status(trial["device_trial_id"], 9.0, lost - 0.1)))
    assert service.reconcile_trials(lost + DEADLINE / 2)[trial["trial_id"]] is R.KEEP
    assert service.reconcile_trials(lost + DEADLINE)[trial["trial_id"]] is R.INTERRUPTED
    ended = service.trial(trial["trial_id"])
    assert ended["status"] == "aborted" and ended["reason"] == "interrupted"
    assert ended["metrics"]["end_reason"] == "interrupted"


def test_service_blip_keeps_trial_until_its_normal_end(svc):
    service, bus, clock, sid = svc
    trial = start(service, sid)
    n, lost = trial["device_trial_id"], clock.t + 1
    before = status(n, 30.0, lost - 0.1)
    bus.set_history("sim-1", sm.DeviceHistory(online=False, lost_at_s=lost, before=before))
    assert service.reconcile_trials(lost + 0.5)[trial["trial_id"]] is R.KEEP
    bus.set_history("sim-1", sm.DeviceHistory(online=True, lost_at_s=lost, regained_at_s=lost + 1,
                                              before=before, after=status(n, 31.6, lost + 1.5)))
    assert service.reconcile_trials(lost + 1.6)[trial["trial_id"]] is R.BLIP
    # the device ends the trial much later: status 0 before the end is applied -- still kept
    bus.set_history("sim-1", sm.DeviceHistory(online=True, lost_at_s=lost, regained_at_s=lost + 1,
                                              before=before, after=status(0, 90.0, lost + 60)))
    assert service.reconcile_trials(lost + 61)[trial["trial_id"]] is R.KEEP
    bus.finish_trial(trial["trial_id"])
    service.drain()
    ended = service.trial(trial["trial_id"])
    assert ended["status"] == "finished" and ended["reason"] != "device_lost"
