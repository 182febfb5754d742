"""``rehab bench idle``: what a device waiting for its next patient costs, at two idle stream rates.

    rehab bench idle [--seconds 15] [--rates 250,50] [--rounds 2]

A router, one MuJoCo stand-in gateway with no trial, its assist and a learner, each its own
process on plain TCP over loopback (the secure bus adds the same TLS cost to both rates), started
once per idle rate (``rehab gateway --idle-stream-rate-hz``) and measured over ``--seconds`` after
a warm-up: CPU of each process in cores, and the total. The rates alternate over ``--rounds`` so
a shared host's load falls on both. The first rate is the baseline: ``vs_first`` gives each
rate's total (and the router + assist + learner part) over its total in the same round. Nothing
is asserted; it prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from rehab.processes import DEVICE_PATH_NICE, ProcessGroup, cpu_seconds, free_port, port_open, wait_until

_WARMUP_S = 8.0  # start-up (imports, MuJoCo, the learner's registry) is over by then


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=15.0, help="measurement window per run (default 15)")
    parser.add_argument("--rates", default="250,50",
                        help="idle stream rates to compare, comma-separated, the first the baseline "
                             "(default 250,50: the trial rate, and the gateway's idle default)")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of the rates (default 2)")
    parser.add_argument("--nice", type=int, default=DEVICE_PATH_NICE, metavar="N",
                        help=f"niceness of router, gateway and assist (default {DEVICE_PATH_NICE})")


def _one(rate_hz: float, seconds: float, nice: int) -> dict:
    run_dir = Path(tempfile.mkdtemp(prefix="rehab-bench-idle-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with ProcessGroup(run_dir, env={"REHAB_INSECURE": "1"}) as group:
        procs = {"router": group.start("router", "router", "--listen", endpoint, nice=nice)}
        wait_until(lambda: port_open(port), 30, "the router", check=group.check)
        procs["assist"] = group.start("assist", "assist", "--device-id", "hd2-1", "--connect", endpoint,
                                      "--log-level", "WARNING", nice=nice)  # fmt: skip
        procs["learner"] = group.start("learner", "learner", "--data", str(run_dir / "learner"),
                                       "--connect", endpoint)  # fmt: skip
        procs["gateway"] = group.start("gateway", "gateway", "--device", "sim", "--device-id", "hd2-1",
                                       "--connect", endpoint, "--idle-stream-rate-hz", f"{rate_hz:g}",
                                       nice=nice)  # fmt: skip
        time.sleep(_WARMUP_S)
        group.check()
        cpu0 = {name: cpu_seconds(p.popen.pid) for name, p in procs.items()}
        t0 = time.monotonic()
        time.sleep(seconds)
        group.check()
        elapsed = time.monotonic() - t0
        cores = {name: round((cpu_seconds(p.popen.pid) - cpu0[name]) / elapsed, 4) for name, p in procs.items()}
    cores["total"] = round(sum(cores.values()), 4)
    cores["router_assist_learner"] = round(cores["router"] + cores["assist"] + cores["learner"], 4)
    return {"idle_stream_rate_hz": rate_hz, "cores": cores, "loadavg_end": list(os.getloadavg())}


def run(args: argparse.Namespace) -> int:
    try:
        rates = [float(r) for r in str(args.rates).split(",") if r.strip()]
        if not rates or any(r <= 0 or r > 1000 for r in rates) or not 1 <= args.seconds <= 600 \
                or not 1 <= args.rounds <= 10:  # fmt: skip
            raise ValueError
    except ValueError:
        print(f"rehab bench idle: --rates must be rates in (0, 1000] Hz (got {args.rates!r}), --seconds "
              f"in [1, 600], --rounds in [1, 10]", file=sys.stderr)  # fmt: skip
        return 2
    report = {"benchmark": "an idle device's processes (no trial) at idle stream rates",
              "seconds": args.seconds, "loadavg_start": list(os.getloadavg()), "rounds": []}
    for _ in range(args.rounds):
        runs = [_one(rate, args.seconds, args.nice) for rate in rates]
        base = runs[0]["cores"]
        for r in runs:
            r["vs_first"] = {k: round(r["cores"][k] / base[k], 3) if base[k] else None
                             for k in ("total", "router_assist_learner")}  # fmt: skip
        report["rounds"].append(runs)
    print(json.dumps(report, indent=2))
    return 0
