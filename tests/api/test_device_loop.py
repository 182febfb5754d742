"""A device's loop health as GET /devices gives it (from the gateway's last status)."""

from __future__ import annotations

from dataclasses import replace

from clinic.bus import LOOP_FIELDS


def test_a_device_without_a_status_has_no_loop_figures(api):
    r = api.call("GET", "/devices/sim-1")
    assert r.status_code == 200 and r.json()["loop"] is None


def test_the_loop_figures_of_the_last_status_are_served(api):
    figures = {"loop_rate_hz": 998.7, "period_jitter_us": 12.5, "max_lateness_us": 80.0,
               "late_cycles": 3, "skipped_cycles": 0, "watchdog_trips": 1, "commands_stale": 2,
               "uptime_s": 42.0}
    assert set(figures) == set(LOOP_FIELDS)
    api.bus.devices["sim-1"] = replace(api.bus.devices["sim-1"], loop=figures)
    listed = {d["device_id"]: d for d in api.call("GET", "/devices").json()}
    assert listed["sim-1"]["loop"] == figures and listed["sim-2"]["loop"] is None
