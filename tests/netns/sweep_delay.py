"""Measure where assistance is withdrawn: one assisted trial per one-way delay on the device link.

    sudo .venv/bin/python -m tests.netns.sweep_delay --delays-ms 0,2,5,7,8,9,10,12 --duration-s 3

Starts the system on three hosts (tests/netns/system.py), runs an assisted door trial at each
delay (applied both ways by the impairment proxy) and prints, per delay, the delay the proxy
really applied and the device's own figures from its record: the share of cycles assisted
(after the first 0.3 s), watchdog trips and cycles refusing a stale command. A measurement, not
a test: the figures depend on the host's load (docs/FAULTS.md quotes a run).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from rehab.impairment import Impairment
from rehab.netns import Hosts, unavailable_reason
from rehab.processes import wait_until
from tests.netns.record import assisted_share
from tests.netns.system import ThreeHostClinic
from wire.flags import StateFlags
from wire.state_batch import COLUMNS


def sweep(clinic: ThreeHostClinic, delays_ms: list[float], duration_s: float) -> list[dict]:
    """One trial per delay; a row of figures per delay."""
    out = []
    for delay_ms in delays_ms:
        clinic.device_link.set_impairment(Impairment(delay_s=delay_ms / 1e3))
        clinic.device_link.reset_measures()
        number = int(clinic.control("start_trial", {
            "task": "door", "person": "patient-1", "phase": "reproduction", "assist": True,
            "seed": 5, "duration_s": duration_s, "end_on_success": False,
            "session_id": "s-sweep"})["trial_id"])  # fmt: skip
        wait_until(lambda: clinic.watch.ended(number), duration_s + 30, f"trial {number} to end",
                   poll_s=0.05, check=clinic.group.check)  # fmt: skip
        stats = clinic.device_link.stats()
        record = clinic.record(number)
        rows, metrics = record.rows(), record.metrics
        stale = int(np.count_nonzero(rows[:, COLUMNS.index("flags")].astype(np.int64)
                                     & int(StateFlags.COMMAND_STALE)))  # fmt: skip
        out.append({"delay_ms": delay_ms,
                    "measured_up_p50_ms": round(stats["up"]["measured"]["p50_ms"], 2),
                    "measured_down_p50_ms": round(stats["down"]["measured"]["p50_ms"], 2),
                    "measured_up_p99_ms": round(stats["up"]["measured"]["p99_ms"], 2),
                    "assisted_share": round(assisted_share(rows, from_trial_s=0.3), 4),
                    "watchdog_trips": metrics.get("watchdog_trips"),
                    "stale_cycles": stale, "cycles": int(rows.shape[0])})  # fmt: skip
        print(json.dumps(out[-1]), flush=True)
    clinic.device_link.set_impairment(Impairment())
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--delays-ms", default="0,2,5,7,8,9,10,12")
    parser.add_argument("--duration-s", type=float, default=3.0)
    args = parser.parse_args(argv)
    reason = unavailable_reason()
    if reason is not None:
        print(f"cannot run: {reason}", file=sys.stderr)
        return 2
    delays = [float(d) for d in args.delays_ms.split(",") if d.strip()]
    with tempfile.TemporaryDirectory(prefix="rehab-sweep-") as tmp, Hosts() as hosts:
        clinic = ThreeHostClinic(hosts, Path(tmp))
        try:
            clinic.start()
            sweep(clinic, delays, args.duration_s)
        finally:
            clinic.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
