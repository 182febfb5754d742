"""The device path's priority: a service started with ``nice`` runs every thread at it.

``ProcessGroup.start(..., nice=N)`` must raise the priority of the whole process, including the
threads zenoh's runtime makes after start-up (Linux keeps a niceness per thread; a
``setpriority`` after the start would miss them). Where the raise is not permitted, the service
still starts, at the ordinary priority, and ``ServiceProcess.nice()`` says so.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rehab.processes import DEVICE_PATH_NICE, ProcessGroup, free_port, port_open, wait_until


def _may_raise_priority() -> bool:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0) - 1)
    except PermissionError:
        return False
    os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0) + 1)
    return True


def _thread_nices(pid: int) -> dict[str, int]:
    nices = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
        nices[f"{name}-{tid}"] = _task_nice(pid, int(tid))
    return nices


def _task_nice(pid: int, tid: int) -> int:
    stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text(errors="replace")
    return int(stat[stat.rindex(")") + 2:].split()[16])


@pytest.mark.parametrize("nice", [DEVICE_PATH_NICE, 0])
def test_a_router_started_at_a_niceness_runs_every_thread_at_it(tmp_path, nice):
    permitted = _may_raise_priority()
    expected = nice if (permitted or nice >= 0) else 0
    port = free_port()
    with ProcessGroup(tmp_path, env={"REHAB_INSECURE": "1"}) as group:
        router = group.start("router", "router", "--listen", f"tcp/127.0.0.1:{port}", nice=nice)
        wait_until(lambda: port_open(port), 30, "the router", check=group.check)
        assert router.nice() == expected
        threads = _thread_nices(router.popen.pid)
        # zenoh's runtime threads exist by now (the router listens): they have it too
        assert len(threads) > 1, threads
        assert set(threads.values()) == {expected}, threads
    assert router.nice() is None  # exited: no niceness to report


def test_the_priority_is_what_the_clinics_units_give_the_device_path():
    units = Path(__file__).resolve().parents[2] / "deploy"
    for unit in ("device-pc/rehab-gateway@.service", "edge-box/rehab-assist@.service",
                 "edge-box/rehab-router.service"):
        assert f"Nice={DEVICE_PATH_NICE}" in (units / unit).read_text().split(), unit
