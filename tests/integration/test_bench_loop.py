"""``rehab bench loop`` end to end, briefly: the system, its plain-socket floor and its zenoh floor
(the same processes, bus and message sizes with no project code) all answer, and the report says
at which priority they ran. Behaviour only: the figures themselves are the benchmark's to print
(no time or rate is asserted here)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rehab.processes import DEVICE_PATH_NICE

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def test_a_short_run_measures_the_system_beside_both_floors():
    done = subprocess.run(
        [sys.executable, "-m", "rehab.cli", "bench", "loop", "--seconds", "1", "--warmup-s", "0.5",
         "--pairs", "1", "--stream-rate-hz", "250", "--bus", "tls", "--link", "router",
         "--floor", "socket,zenoh"],
        capture_output=True, text=True, timeout=280)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout)
    run = report["runs"][0]
    for measured in (run["zenoh"]["tls"], run["socket"], run["zenoh_floor"]["tls"]):
        assert measured["messages"] > 0 and measured["answered"] > 0
        assert len(measured["cores_per_pair"]) == 1 and measured["cores_per_pair"][0] > 0
    assert set(run["zenoh_floor"]["tls"]["cpu_us_per_cycle"]) == {"zdevice", "zecho", "router"}
    assert run["system_vs_zenoh_floor"]["tls"]["cores_per_pair"] > 0
    assert report["host"]["nice"]["asked"] == DEVICE_PATH_NICE
    assert report["host"]["nice"]["granted"] in (DEVICE_PATH_NICE, 0)


def test_an_unknown_floor_is_refused_by_name():
    done = subprocess.run([sys.executable, "-m", "rehab.cli", "bench", "loop", "--floor", "zenohh"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "--floor" in done.stderr
