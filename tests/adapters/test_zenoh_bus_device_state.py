"""The REST service's view of a device: a trial_ended newer than the last DeviceStatus ends
"running" at once, without waiting for the next status (~2 Hz). Without it a therapist who
rearmed a protective stop right after the trial's end saw the device "running" a trial that
had ended (tests/integration/test_clinic_flow.py::test_telemetry_protective_stop_and_rearm
failed so once the recording verdict came by event, sooner than the learner used to be polled).

In process: the bus and the test's publishers share one zenoh peer session that connects
nowhere (a session delivers its own publications to its own subscribers).
"""

from __future__ import annotations

import pytest

from clinic.zenoh_bus import ZenohBus
from rehab.processes import wait_until
from wire.keys import Keys
from wire.messages import DeviceStatus, SessionEvent, encode
from wire.network import NetworkSettings

DEVICE = "hd2-1"
KEYS = Keys("rehab", DEVICE)


@pytest.fixture
def bus():
    session = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()
    token = session.liveliness().declare_token(KEYS.alive("gateway", DEVICE))
    bus = ZenohBus(session)
    wait_until(lambda: bus.device_status(DEVICE).online, 5.0, "the gateway's token")
    yield bus, session
    bus.close()
    token.undeclare()
    session.close()


def status(session, stamp_ns: int, trial_id: int) -> None:
    session.put(KEYS.status, encode(DeviceStatus(seq=stamp_ns, stamp_ns=stamp_ns, device_id=DEVICE,
                                                 uptime_s=stamp_ns * 1e-9, trial_id=trial_id)))  # fmt: skip


def ended(session, stamp_ns: int, trial_id: int) -> None:
    session.put(KEYS.session, encode(SessionEvent(seq=stamp_ns, stamp_ns=stamp_ns, event="trial_ended",
                                                  trial_id=trial_id, task="door")))  # fmt: skip


def state_becomes(bus: ZenohBus, state: str) -> str:
    return wait_until(lambda: bus.device_status(DEVICE).state == state and state, 5.0,
                      f"the device {state}")  # fmt: skip


def test_an_end_newer_than_the_last_status_means_idle(bus):
    b, session = bus
    status(session, 1_000, trial_id=3)
    state_becomes(b, "running")
    ended(session, 2_000, trial_id=3)
    state_becomes(b, "idle")
    assert b.device_status(DEVICE).current_trial_id is None
    status(session, 1_500, trial_id=3)  # a status sent before the end, arriving after it
    assert b.device_status(DEVICE).state == "idle"
    status(session, 3_000, trial_id=4)  # the next trial
    state_becomes(b, "running")


def test_an_end_older_than_the_status_does_not_hide_a_running_trial(bus):
    b, session = bus
    ended(session, 1_000, trial_id=3)  # e.g. a restarted gateway's numbers start again
    status(session, 2_000, trial_id=3)
    state_becomes(b, "running")
