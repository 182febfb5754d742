"""`rehab assist`: run the edge assist service for one device until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import sys

from rehab.lifecycle import stop_event
from wire.keys import Keys
from wire.network import NetworkSettings, add_network_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device-id", default="hd2-1", help="device to assist (default hd2-1)")
    parser.add_argument("--force-limit", type=float, default=None, help="assist saturation per axis, N")
    parser.add_argument("--fixed-gains", action="store_true",
                        help="use the fixed-gain PID (K0, I0, D0) for every trial, for comparison")
    parser.add_argument("--log-level", default="INFO")
    add_network_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from assist.adaptive_pid import AdaptivePidSettings
    from assist.service import AssistService, AssistServiceSettings

    logging.basicConfig(level=args.log_level, format="%(asctime)s assist %(levelname)s %(message)s")
    # The hot path (a zenoh callback thread) shares the GIL with the model worker: hand it over
    # every 0.5 ms (default 5 ms) so a model being prepared never delays a command past its hold.
    sys.setswitchinterval(0.0005)
    network = NetworkSettings.from_args(args)
    pid = AdaptivePidSettings()
    if args.force_limit is not None:
        pid = replace(pid, force_limit_n=args.force_limit)
    if args.fixed_gains:
        pid = replace(pid, adaptive=False)
    keys = Keys(network.prefix, args.device_id)
    stop = stop_event()
    with network.open_session() as session:
        service = AssistService(session, keys, AssistServiceSettings(pid=pid))
        logging.info("assisting %s (prefix %s)", args.device_id, network.prefix)
        try:
            stop.wait()
        finally:
            service.close()
    return 0
