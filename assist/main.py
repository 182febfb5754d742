"""`rehab assist`: run the edge assist service for one device until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Mapping

from rehab.lifecycle import settle_heap, stop_event
from wire.keys import Keys
from wire.errors import InvalidSettingsError
from wire.network import NetworkSettings, add_network_arguments, assist_link_settings


#: Variables that override this job's own flags (a settings file's value yields to them).
ENV_VARS = {"model_verify_key": "REHAB_MODEL_VERIFY_KEY"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device-id", default="hd2-1", help="device to assist (default hd2-1)")
    parser.add_argument("--force-limit", type=float, default=None, help="assist saturation per axis, N")
    parser.add_argument("--fixed-gains", action="store_true",
                        help="use the fixed-gain PID (K0, I0, D0) for every trial, for comparison")
    parser.add_argument("--model-verify-key", action="append", default=None, metavar="PEM",
                        help="the learner's model-signing public key (model-signing.pub); repeatable, for a "
                             "key rotation (env REHAB_MODEL_VERIFY_KEY, comma-separated). Required with TLS")
    parser.add_argument("--gateway-connect", action="append", default=None, metavar="ENDPOINT",
                        help="take the state from, and send commands to, the gateway's own listener at "
                             "ENDPOINT (its --assist-listen) instead of through the router; everything "
                             "else still goes through the router")
    parser.add_argument("--log-level", default="INFO")
    add_network_arguments(parser)


def model_verifier(args: argparse.Namespace, network: NetworkSettings, env: Mapping[str, str] | None = None):
    """The verifier of the learner's model signatures: keys from ``--model-verify-key`` (else
    ``REHAB_MODEL_VERIFY_KEY``); none is refused on the secure bus (``verifier_for``)."""
    from assist.model_intake import verifier_for
    from wire.model_signing import read_verify_keys

    env = os.environ if env is None else env
    given = args.model_verify_key or [env.get("REHAB_MODEL_VERIFY_KEY", "")]
    paths = [p.strip() for item in given for p in item.split(",") if p.strip()]
    return verifier_for(read_verify_keys(paths), network.secure)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from assist.adaptive_pid import AdaptivePidSettings
    from assist.service import AssistService, AssistServiceSettings

    logging.basicConfig(level=args.log_level, format="%(asctime)s assist %(levelname)s %(message)s")
    # The hot path (a zenoh callback thread) shares the GIL with the model worker: hand it over
    # every 0.5 ms (default 5 ms) so a model being prepared never delays a command past its hold.
    sys.setswitchinterval(0.0005)
    try:
        network = NetworkSettings.from_args(args).require_secure()
        verifier = model_verifier(args, network)
        link = (None, None)
        if args.gateway_connect:
            link = assist_link_settings(network, tuple(ep.strip() for item in args.gateway_connect
                                                       for ep in item.split(",") if ep.strip()))  # fmt: skip
    except InvalidSettingsError as exc:
        print(f"rehab assist: {exc}", file=sys.stderr)
        return 2
    pid = AdaptivePidSettings()
    if args.force_limit is not None:
        pid = replace(pid, force_limit_n=args.force_limit)
    if args.fixed_gains:
        pid = replace(pid, adaptive=False)
    keys = Keys(network.prefix, args.device_id)
    stop = stop_event()
    with network.open_session() as session, _maybe_open(*link) as link_session:
        service = AssistService(session, keys, AssistServiceSettings(pid=pid), verifier=verifier,
                                link_session=link_session)  # fmt: skip
        logging.info("assisting %s (prefix %s, state %s); %s", args.device_id, network.prefix,
                     f"direct from {','.join(link[0].connect)}" if link[0] else "through the router",
                     verifier.description)  # fmt: skip
        settle_heap("assist started")  # no full GC pass over start-up's heap on the hot path
        try:
            stop.wait()
        finally:
            service.close()
    return 0


def _maybe_open(settings: NetworkSettings | None, extra: dict | None):
    """The direct link's session, or a context that yields None."""
    from contextlib import nullcontext

    return nullcontext() if settings is None else settings.open_session(extra)
