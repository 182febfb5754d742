"""``rehab gateway``: the device gateway (MuJoCo stand-in or the HD2's UDP bridge) at 1 kHz.

    rehab gateway --device sim --device-id hd2-1 --task door [--connect tcp/127.0.0.1:7447]
    rehab gateway --device udp --udp-listen 0.0.0.0:18001 --udp-peer 192.168.0.20:18002
    rehab gateway --device udp --fake-peer      # with a local UDP device emulator

SIGINT/SIGTERM stop the loop; the force is zeroed before the session closes.
"""

from __future__ import annotations

import argparse
import logging
import sys

from rehab.lifecycle import settle_heap, stop_event
from wire.errors import InvalidIdError, InvalidSettingsError
from wire.keys import Keys, validate_id
from wire.network import NetworkSettings, add_network_arguments, gateway_link_settings
from wire.tasks import TASK_NAMES

log = logging.getLogger("rehab.gateway")

#: The state stream's rate between trials. Nothing closes a loop on it then (the assist answers
#: trial states only, the learner records trials only); a screen showing the idle handle needs
#: no more than 50 Hz, and each message not sent is one the router, the assist and the learner
#: do not handle (a clinic's devices wait for their next patient most of the day).
IDLE_STREAM_RATE_HZ = 50.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Gateway flags plus the shared network flags."""
    parser.add_argument("--device", choices=("sim", "udp"), default="sim")
    parser.add_argument("--device-id", default="hd2-1")
    parser.add_argument("--task", default="door", help=f"task rendered when idle ({', '.join(TASK_NAMES)})")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="device loop rate")
    parser.add_argument("--stream-rate-hz", type=float, default=250.0,
                        help="state messages per second, each carrying every sample since the "
                             "last (250: 4 samples a message; 1000: the per-sample round trip)")
    parser.add_argument("--idle-stream-rate-hz", type=float, default=IDLE_STREAM_RATE_HZ,
                        help="state messages per second between trials, when only a screen reads "
                             f"them (default {IDLE_STREAM_RATE_HZ:g}: 20 samples a message; every "
                             "sample is still sent)")
    parser.add_argument("--status-period-s", type=float, default=0.5)
    parser.add_argument("--max-force-n", type=float, default=20.0,
                        help="total force limit, per axis and on the vector's norm")
    parser.add_argument("--max-assist-n", type=float, default=15.0, help="assist limit (norm)")
    parser.add_argument("--max-rate-n-per-s", type=float, default=3000.0,
                        help="assist rate-of-change limit (norm)")
    parser.add_argument("--command-timeout-s", type=float, default=0.012,
                        help="longest a command is held (a command's own hold_s may shorten it)")
    parser.add_argument("--ramp-time-s", type=float, default=0.008)
    parser.add_argument("--keep-trials", type=int, default=4)
    parser.add_argument("--udp-listen", default="127.0.0.1:18001", help="udp: local host:port")
    parser.add_argument("--udp-peer", default="127.0.0.1:18002", help="udp: device host:port")
    parser.add_argument("--fake-peer", action="store_true", help="udp: run the device emulator")
    parser.add_argument("--assist-listen", action="append", default=None, metavar="ENDPOINT",
                        help="listen on ENDPOINT (tls/host:port) for this device's assist: state and "
                             "commands skip the router (mTLS + the gateway's own access control; "
                             "the assist's --gateway-connect)")
    add_network_arguments(parser)


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise InvalidSettingsError(f"{text!r} must be host:port")
    return host, int(port)


def stream_period_cycles(rate_hz: float, stream_rate_hz: float, flag: str = "--stream-rate-hz") -> int:
    """Loop cycles per state message; the stream rate must divide the loop rate."""
    if not (rate_hz > 0 and stream_rate_hz > 0 and stream_rate_hz <= rate_hz):
        raise InvalidSettingsError(f"{flag} {stream_rate_hz} must be in (0, {rate_hz}]")
    cycles = round(rate_hz / stream_rate_hz)
    if abs(cycles * stream_rate_hz - rate_hz) > 1e-6 * rate_hz:
        raise InvalidSettingsError(
            f"{flag} {stream_rate_hz} must divide --rate-hz {rate_hz} (e.g. 250, 500, 1000)")
    return cycles


def build_core_factory(args: argparse.Namespace, extra_stop: list):
    """A factory ``(publish_state, emit) -> GatewayCore`` for the chosen device."""
    from gateway.loop import GatewayCore
    from gateway.safety import Safety, SafetyLimits
    from simulator.tasks import make_task
    from wire.state_batch import MAX_ROWS

    if args.device == "sim":
        from gateway.device import SimDevice

        device = SimDevice(args.task)
        device_max = [float(v) for v in device.max_force_n]
    else:
        from gateway.udp_bridge import FakeHD2Peer, UdpDevice

        local, peer = _host_port(args.udp_listen), _host_port(args.udp_peer)
        if args.fake_peer:
            fake = FakeHD2Peer(bind=peer, gateway=local)
            fake.start()
            extra_stop.append(fake.stop)
        device = UdpDevice(bind=local, peer=peer)
        extra_stop.append(device.close)
        device_max = [args.max_force_n] * 3
    limits = SafetyLimits(
        max_force_n=tuple(min(args.max_force_n, m) for m in device_max),
        max_force_norm_n=args.max_force_n,
        max_assist_n=args.max_assist_n,
        max_rate_n_per_s=args.max_rate_n_per_s,
        command_timeout_s=args.command_timeout_s,
        ramp_time_s=args.ramp_time_s,
    )
    task = make_task(args.task)
    publish_every = stream_period_cycles(args.rate_hz, args.stream_rate_hz)
    idle_every = stream_period_cycles(args.rate_hz, args.idle_stream_rate_hz, "--idle-stream-rate-hz")
    if not idle_every <= MAX_ROWS:
        raise InvalidSettingsError(f"--idle-stream-rate-hz {args.idle_stream_rate_hz} puts {idle_every} "
                                   f"samples in a message; at most {MAX_ROWS}")

    def factory(publish_state, emit):
        return GatewayCore(device, task, Safety(limits), publish_state, emit,
                           device_id=args.device_id, rate_hz=args.rate_hz, make_task=make_task,
                           keep_trials=args.keep_trials, publish_every=publish_every,
                           idle_publish_every=idle_every)  # fmt: skip

    return factory


def session_settings(settings: NetworkSettings, args: argparse.Namespace) -> tuple[NetworkSettings, dict]:
    """The session's settings and extra zenoh entries: as given, or with ``--assist-listen``
    the direct link's (:func:`wire.network.gateway_link_settings`)."""
    if not args.assist_listen:
        return settings, {}
    listen = tuple(ep.strip() for item in args.assist_listen for ep in item.split(",") if ep.strip())
    return gateway_link_settings(settings, listen, args.device_id)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``rehab gateway``."""
    import zenoh

    from gateway.service import GatewayService

    try:
        settings = NetworkSettings.from_args(args).require_secure()
        validate_id(args.device_id, "device_id")
        settings, extra = session_settings(settings, args)
        keys = Keys(settings.prefix, args.device_id)
        cleanups: list = []
        factory = build_core_factory(args, cleanups)
    except (InvalidSettingsError, InvalidIdError, ValueError, OSError) as exc:
        print(f"rehab gateway: {exc}", file=sys.stderr)
        return 2
    stop = stop_event()
    with zenoh.open(settings.to_zenoh_config(extra)) as session:
        service = GatewayService(session, keys, factory, status_period_s=args.status_period_s,
                                 rate_hz=args.rate_hz)  # fmt: skip
        print(f"gateway {keys.device_id} running ({args.device}) on {keys.state}", flush=True)
        settle_heap("gateway started")  # no full GC pass over start-up's heap in the 1 kHz loop
        try:
            service.run(stop)
        except Exception:  # noqa: BLE001 - the loop died: force is zero; exit so a supervisor restarts us
            log.critical("gateway %s: the device loop died; force zeroed, exiting", keys.device_id,
                         exc_info=True)  # fmt: skip
            return 1
        finally:
            service.close()
            for cleanup in cleanups:
                cleanup()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m gateway.main``."""
    parser = argparse.ArgumentParser(prog="rehab gateway", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
