"""``rehab router``: a Zenoh router from zenoh-python (no zenohd needed).

Runs until SIGINT or SIGTERM, then closes the session. Prints one line
``router listening on <endpoints>`` on stdout once the session is open (tests wait for it or
for the TCP port).

Secure mode (docs/SECURITY.md): with ``--tls-ca/--tls-cert/--tls-key`` (or ``REHAB_TLS_*``) the
router listens on ``tls/...`` only, requires every client's certificate to be signed by the
clinic CA, and enforces the access control generated from the role table (:mod:`wire.acl`),
whose subjects are certificate common names::

    rehab router --listen tls/127.0.0.1:7447 --tls-ca ca.pem --tls-cert router.pem \\
        --tls-key router.key --acl-devices hd2-1,hd2-2       # or --acl-pki DIR

Access control is always on with TLS (default deny; with no device ids only the learner and
the api are granted anything) and refused without it: without certificates nobody's identity
is known. ``--acl-print`` prints the generated ``access_control`` JSON and exits.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading

from wire.errors import InvalidSettingsError
from wire.network import NetworkSettings, add_network_arguments

log = logging.getLogger("rehab.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Network flags; ``--mode`` defaults to router and ``--listen`` to tcp/127.0.0.1:7447."""
    add_network_arguments(parser)
    acl = parser.add_argument_group("access control (needs TLS; subjects are certificate CNs)")
    acl.add_argument("--acl-devices", action="append", default=None, metavar="DEV[,DEV...]",
                     help="device ids whose gateway-<dev>/assist-<dev> certificates are granted "
                          "their device's keys (repeatable or comma-separated)")
    acl.add_argument("--acl-pki", default=None, metavar="DIR",
                     help="take the device ids from the gateway-*/assist-* certificates in DIR")
    acl.add_argument("--acl-print", action="store_true",
                     help="print the generated access_control JSON and exit")


def acl_devices(args: argparse.Namespace) -> list[str]:
    """Device ids from ``--acl-devices`` and ``--acl-pki`` (deduplicated, in order)."""
    devices: list[str] = []
    for item in getattr(args, "acl_devices", None) or ():
        devices += [d.strip() for d in item.split(",") if d.strip()]
    pki_dir = getattr(args, "acl_pki", None)
    if pki_dir:
        from pathlib import Path

        from wire.pki import devices_in

        if not Path(pki_dir).is_dir():
            raise InvalidSettingsError(f"--acl-pki {pki_dir!r} is not a directory")
        devices += devices_in(pki_dir)
    return list(dict.fromkeys(devices))


def access_control_for(settings: NetworkSettings, devices: list[str]) -> dict | None:
    """The router's ``access_control`` for ``settings``: on with TLS, refused without it."""
    from wire.acl import router_access_control

    if not settings.secure:
        if devices:
            raise InvalidSettingsError(
                "access control needs TLS (certificate common names are the identities): "
                "give --tls-ca/--tls-cert/--tls-key, or drop --acl-devices/--acl-pki")  # fmt: skip
        return None
    try:
        return router_access_control(settings.prefix, devices)
    except ValueError as exc:
        raise InvalidSettingsError(str(exc)) from None


def serve(settings: NetworkSettings, stop: threading.Event, access_control: dict | None = None) -> None:
    """Open a router session with ``settings`` (and ``access_control``) until ``stop`` is set."""
    import zenoh

    extra = {"access_control": access_control} if access_control is not None else None
    with zenoh.open(settings.to_zenoh_config(extra)):
        mode = "TLS+ACL" if access_control is not None else "plain, no access control"
        print(f"router listening on {','.join(settings.listen)} ({mode})", flush=True)
        while not stop.wait(0.5):
            pass


def run(args: argparse.Namespace) -> int:
    """Entry point of ``rehab router``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    try:
        settings = NetworkSettings.from_args(args, default_mode="router").require_secure()
        devices = acl_devices(args)
        access_control = access_control_for(settings, devices)
    except InvalidSettingsError as exc:
        print(f"rehab router: {exc}", file=sys.stderr)
        return 2
    if settings.mode != "router":
        print(f"rehab router: --mode must be router, not {settings.mode}", file=sys.stderr)
        return 2
    if getattr(args, "acl_print", False):
        if access_control is None:
            print("rehab router: no access control without TLS (give --tls-ca/--tls-cert/--tls-key)",
                  file=sys.stderr)  # fmt: skip
            return 2
        print(json.dumps(access_control, indent=2))
        return 0
    if access_control is not None:
        import zenoh

        # zenoh's own warnings (refused TLS handshakes, e.g. a certificate of another CA) go to
        # the router's log; RUST_LOG overrides the level (e.g. zenoh::net::routing=debug shows
        # every message the ACL denies).
        zenoh.init_log_from_env_or("warn")
        log.info("access control on: default deny; subjects %s",
                 ", ".join(s["id"] for s in access_control["subjects"]))  # fmt: skip
        if not devices:
            log.warning("no --acl-devices/--acl-pki: no gateway or assist is granted anything")
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    serve(settings, stop, access_control)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m wire.router_main``."""
    parser = argparse.ArgumentParser(prog="rehab router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
