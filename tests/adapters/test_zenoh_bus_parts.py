"""The REST service's bus parts alone (``clinic.zenoh_devices.DeviceDirectory``,
``clinic.zenoh_trials.TrialCorrelator``), each built with only what it takes and fed the
samples its subscribers would get: no zenoh session is opened (a stand-in one records what
would be sent)."""

from __future__ import annotations

import threading
from types import SimpleNamespace

from clinic import bus as busmod
from clinic.zenoh_devices import DeviceDirectory
from clinic.zenoh_trials import TrialCorrelator
from wire.keys import Keys
from wire.messages import DecodeCounters, DeviceStatus, SessionEvent, encode

KEYS, DEVICE = Keys("rehab"), "hd2-1"


class _Liveliness:
    def get(self, key, timeout):
        return []


class _Session:
    """What the parts may ask of a session here: liveliness (nothing present), no answers."""

    def liveliness(self):
        return _Liveliness()

    def get(self, selector, timeout):
        return []


def _sample(key: str, msg) -> SimpleNamespace:
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: encode(msg)))


def _directory(trial_name=lambda device, number: None) -> DeviceDirectory:
    return DeviceDirectory(_Session(), KEYS, timeout_s=1.0, status_counters=DecodeCounters(),
                           fault_counters=DecodeCounters(), trial_name=trial_name)  # fmt: skip


def test_a_gateway_lost_is_told_once_and_its_history_kept():
    devices, lost, gone = _directory(), [], []
    devices.on_device_lost(lost.append)
    devices.on_gateway_gone(gone.append)
    devices.set_alive(KEYS.alive("gateway", DEVICE), True)
    assert devices.device_status(DEVICE).online and lost == [] and gone == []
    devices.set_alive(KEYS.alive("gateway", DEVICE), False)
    assert lost == [DEVICE] and gone == [DEVICE]
    history = devices.device_history(DEVICE)
    assert not history.online and history.lost_at_s is not None and history.regained_at_s is None


def test_the_running_trial_is_named_by_the_correlator_until_its_end_is_noted():
    devices = _directory(trial_name=lambda device, number: f"clinic-{device}-{number}")
    devices.set_alive(KEYS.alive("gateway", DEVICE), True)
    devices.on_status(_sample(KEYS.for_device(DEVICE).status,
                              DeviceStatus(seq=1, stamp_ns=1_000, device_id=DEVICE, uptime_s=1.0, trial_id=4)))
    info = devices.device_status(DEVICE)
    assert (info.state, info.current_trial_id) == ("running", "clinic-hd2-1-4")
    devices.note_trial_ended(DEVICE, 4, 2_000)
    info = devices.device_status(DEVICE)
    assert (info.state, info.current_trial_id) == ("idle", None)


def test_a_trial_end_without_an_assist_is_delivered_saying_so_and_noted_on_the_device():
    devices = _directory()
    trials = TrialCorrelator(_Session(), KEYS, devices, timeout_s=1.0, summary_wait_s=0.05,
                             session_counters=DecodeCounters(), assist_counters=DecodeCounters())  # fmt: skip
    got, delivered = [], threading.Event()
    trials.on_trial_ended(lambda ended: (got.append(ended), delivered.set()))
    try:
        end = SessionEvent(seq=2, stamp_ns=5_000, event="trial_ended", session_id="s-1", trial_id=4,
                           task="door", metrics={"end_reason": "timeout"})  # fmt: skip
        trials.on_session(_sample(KEYS.for_device(DEVICE).session, end))
        assert delivered.wait(5.0)
        (ended,) = got
        assert isinstance(ended, busmod.TrialEnded) and ended.device_trial_id == 4 and ended.trial_id == ""
        assert ended.metrics["assist_summary_missing"] == f"no assist service online for device {DEVICE!r}"
        assert devices._devices[DEVICE].ended == (4, 5_000)
    finally:
        trials.close()
