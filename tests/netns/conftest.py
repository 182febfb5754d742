"""Fixtures of the three-host tests (issue 12): the hosts as network namespaces, and the system
started on them once for the whole package (tests/netns/system.py): starting it costs ~20 s,
and the crash tests (test_service_crashes.py, last in order) restart what they kill, so every
module can share one system.

* ``hosts`` — :class:`rehab.netns.Hosts` (device-pc, edge-box, server on one bridge); SKIPPED,
  saying why, where namespaces cannot be made (not root, no ``ip``, no permission). Removed at
  the end, also on failure; a killed earlier run's namespaces are removed before.
* ``clinic`` — :class:`tests.netns.system.ThreeHostClinic` started on them; stopped at the end.
* ``healthy_link`` (autouse) — after each test the device link is healed and unimpaired again
  and no trial is left running, whatever the test did.
"""

from __future__ import annotations

import pytest

from rehab.impairment import Impairment
from rehab.netns import Hosts, unavailable_reason


@pytest.fixture(scope="package")
def hosts():
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(f"three-host tests need network namespaces: {reason}")
    with Hosts() as made:
        yield made


@pytest.fixture(scope="package")
def clinic(hosts, tmp_path_factory):
    from tests.netns.system import ThreeHostClinic

    system = ThreeHostClinic(hosts, tmp_path_factory.mktemp("three-hosts"))
    try:
        try:
            system.start()
        except Exception as exc:  # noqa: BLE001 - say which service failed, with its log
            logs = "\n".join(f"--- {name}:\n{system.logs(name, 20)}" for name in system.group.services)
            pytest.fail(f"the system did not start on three hosts: {exc}\n{logs}")
        yield system
    finally:
        system.stop()


@pytest.fixture(autouse=True)
def healthy_link(request):
    yield
    if "clinic" not in request.fixturenames:
        return
    system = request.getfixturevalue("clinic")
    system.device_link.heal()
    system.device_link.set_impairment(Impairment())
    try:
        system.control("stop_trial", timeout_s=10.0)
    except Exception:  # noqa: BLE001 - best effort: the next test starts its own trial anyway
        pass
