"""``rehab bench loop``: the state→command round trip over Zenoh beside a plain-socket floor.

    rehab bench loop [--seconds 20] [--pairs 1,2,4] [--stream-rate-hz 250,1000] [--bus tls,tcp]
                     [--link router,p2p] [--floor socket,zenoh] [--nice -10]

For each stream rate (250: the default multi-rate loop, 4 samples a message; 1000: the
per-sample round trip) and each pair count N, runs with the same process layout:

* **zenoh**, once per ``--bus``: ``tls`` is the clinic's path (a throwaway CA, mTLS on every
  link, the router's access control), ``tcp`` plain TCP (``REHAB_INSECURE``); the report gives
  ``tls_vs_tcp`` ratios, the cost of securing the bus measured in the same run; ``--link p2p``
  adds ``tls-p2p``, state and commands on the gateway's own mTLS + ACL listener for its assist
  (the router carries the rest), and ``p2p_vs_router`` ratios. A router, N
  gateways and N assists, each its own process. The gateways are the
  real ``gateway`` code (GatewayService + GatewayCore + the MuJoCo stand-in, 1 kHz on absolute
  deadlines) started as ``bench loop --role gateway``, which only adds a timestamp when each
  state is handed to its publisher and when each command arrives (its ``state_seq`` names the
  state): the round trip is measured where it matters, at the gateway. Each gateway runs an
  assisted patient trial of the door task, so the assists do their full per-cycle work with a
  model this process serves (``rehab/models/*/current`` and the version queryable).
* **socket** — the floor: a relay process (the router's place), N "device" processes sending a
  state-sized frame every 1 ms on absolute deadlines over loopback TCP, N "echo" processes
  answering each with a command-sized frame naming it.
* **zenoh floor** (``--floor zenoh``): the same layout on the same secure bus and path (the
  gateway's and the assist's certificates, keys and QoS, through the router or on the direct
  link), a 1 kHz deadline loop publishing state-sized messages at the stream rate and an
  ``indirect=False`` callback answering each — no project code in between: what zenoh-python
  itself costs per pair here. ``system_vs_zenoh_floor`` gives the system over it, so a CPU
  target can be read against what the transport alone leaves.

Every measured process starts at ``--nice`` (default the clinic units' ``Nice=-10``, where the
user may raise priorities; ``host.nice`` says what was granted).

Both measure over ``--seconds`` after a warm-up. Printed as JSON: p50/p99/p99.9 of the round
trip (µs, over answered messages, also in stream periods), the share answered within 1 ms and
within one and two stream periods (unanswered count as late), ratios against the socket floor,
the CPU each process used (per 1 kHz cycle, and per pair in cores: gateway + assist + its share
of the router) and by thread kind (``threads_us_per_cycle``: the loop, zenoh's rx/tx pools,
Python workers), and from the gateway's own record over the window its watchdog trips and the
assist dropouts (``gateway.trials.assist_measures``). Nothing is asserted: the host may be
shared, so read the ratios, not the absolute times. Every wait has a timeout; it stops by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from rehab.lifecycle import settle_heap
from rehab.processes import (DEVICE_PATH_NICE, ProcessGroup, ServiceDied, cpu_seconds, free_port, port_open,
                             wait_until)

RATE_HZ = 1000.0
_FRAME = struct.Struct("<HQ")  # length, seq — then padding up to the message size
_HELLO_TIMEOUT_S = 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window per run (default 20)")
    parser.add_argument("--pairs", default="1,2,4", help="pair counts, comma-separated (default 1,2,4)")
    parser.add_argument("--stream-rate-hz", default="250,1000",
                        help="state message rates to compare, comma-separated (default 250,1000)")
    parser.add_argument("--bus", default="tls,tcp",
                        help="zenoh transports to compare: tls (mTLS + ACL), tcp (plain); default both")
    parser.add_argument("--link", default="router",
                        help="paths of state and command to compare: router (through it), p2p (the "
                             "gateway's own listener, --assist-listen/--gateway-connect; tls only); "
                             "default router")
    parser.add_argument("--floor", default="socket",
                        help="floors measured beside the system, comma-separated: socket (plain TCP "
                             "frames through a relay), zenoh (the same processes and message sizes "
                             "on the same bus, tls through the router, but no project code: what "
                             "zenoh-python itself costs per pair); default socket")
    parser.add_argument("--warmup-s", type=float, default=2.0, help="warm-up before each window (default 2)")
    parser.add_argument("--nice", type=int, default=DEVICE_PATH_NICE, metavar="N",
                        help="niceness of every process measured (router, gateways, assists; relay, "
                             f"devices, echoes of the floor), as the clinic's units run the device path "
                             f"(default {DEVICE_PATH_NICE}; needs root or CAP_SYS_NICE; 0: ordinary)")
    parser.add_argument("--keep-logs", action="store_true", help="keep the run directory and print its path")
    # Internal: the roles the orchestrator starts as processes.
    hidden = argparse.SUPPRESS
    parser.add_argument("--role", choices=("gateway", "relay", "device", "echo", "zdevice", "zecho"),
                        default=None, help=hidden)
    parser.add_argument("--device-id", default="bench-1", help=hidden)
    parser.add_argument("--connect", default=None, help=hidden)
    parser.add_argument("--out", default=None, help=hidden)
    parser.add_argument("--link-endpoint", default=None, help=hidden)


# -- measurement shared by both kinds of device ----------------------------------------------
def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds used so far by the threads of ``pid``, by kind: ``main`` (the process's first
    thread: the gateway's 1 kHz loop), ``python`` (other Python threads: workers, the default
    callback handlers), and zenoh's runtime pools by name (``rx``: receiving, where an
    ``indirect=False`` callback runs; ``tx``, ``acc``, ``net``, ``app``); Linux ``/proc``."""
    out: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat", "rb") as fh:
                stat = fh.read().decode(errors="replace")
        except OSError:  # the thread ended meanwhile
            continue
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        kind = "main" if tid == str(pid) else name.rstrip("0123456789").rstrip("-") or name
        if kind.startswith("python"):
            kind = "python"
        out[kind] = out.get(kind, 0.0) + (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def _threads_delta(before: dict[str, float], after: dict[str, float], cycles: float) -> dict[str, float]:
    """µs per 1 kHz cycle of each thread kind between two :func:`thread_cpu` readings."""
    return {k: round((after[k] - before.get(k, 0.0)) / max(cycles, 1e-9) * 1e6, 1)
            for k in sorted(after) if after[k] - before.get(k, 0.0) > 0}  # fmt: skip



class RoundTrips:
    """Publish and first-answer times (perf_counter_ns) indexed by state sequence number."""

    def __init__(self, n: int) -> None:
        self.pub_ns = np.zeros(n, dtype=np.int64)
        self.ans_ns = np.zeros(n, dtype=np.int64)
        self.n = n

    def published(self, seq: int) -> None:
        if 0 <= seq < self.n:
            self.pub_ns[seq] = time.perf_counter_ns()

    def answered(self, seq: int) -> None:
        if 0 <= seq < self.n and self.ans_ns[seq] == 0:
            self.ans_ns[seq] = time.perf_counter_ns()

    def latencies_us(self, first: int, last: int) -> tuple[np.ndarray, int]:
        """Round trips (µs) of the answered states in [first, last) and how many were sent."""
        pub, ans = self.pub_ns[first:last], self.ans_ns[first:last]
        sent = pub > 0
        ok = sent & (ans > 0)
        return (ans[ok] - pub[ok]) / 1e3, int(sent.sum())


def _window(out: Path, seq_now, warmup_s: float, seconds: float, rt: RoundTrips,
            safety=None) -> None:  # fmt: skip
    """Warm up, write the start marker, measure ``seconds``, write the result (latencies + CPU;
    with ``safety(first, last)`` the gateway's trips and dropouts over the window too)."""
    time.sleep(warmup_s)
    first, cpu0, t0 = seq_now(), cpu_seconds(os.getpid()), time.monotonic()
    threads0 = thread_cpu(os.getpid())
    out.with_suffix(".started").write_text(str(time.time()))
    time.sleep(seconds)
    last, cpu1, elapsed = seq_now(), cpu_seconds(os.getpid()), time.monotonic() - t0
    threads = _threads_delta(threads0, thread_cpu(os.getpid()), last - first)
    time.sleep(0.1)  # let the answers to the last states arrive
    lat, sent = rt.latencies_us(first, last)
    np.save(out.with_suffix(".npy"), lat)
    result = {"cycles": last - first, "sent": sent, "answered": int(lat.size), "elapsed_s": elapsed,
              "cpu_s": cpu1 - cpu0, "threads_us_per_cycle": threads}  # fmt: skip
    if safety is not None:
        result.update(safety(first, last))
    out.write_text(json.dumps(result))


# -- role: the real gateway, timed ------------------------------------------------------------
def _run_gateway(args: argparse.Namespace) -> int:
    import signal

    from gateway import main as gateway_main
    from gateway.loop import CommandSlot
    from gateway.service import GatewayService
    from wire.keys import Keys
    from wire.network import NetworkSettings

    parser = argparse.ArgumentParser()
    gateway_main.add_arguments(parser)
    link = ["--assist-listen", args.link_endpoint] if args.link_endpoint else []
    gargs = parser.parse_args(["--device", "sim", "--device-id", args.device_id, "--connect", args.connect,
                               "--stream-rate-hz", str(args.stream_rate_hz), *link])  # fmt: skip
    rt = RoundTrips(int((args.warmup_s + args.seconds + 90) * RATE_HZ))
    box: list = []

    class TimedSlot(CommandSlot):
        __slots__ = ()

        def offer(self, cmd):  # called by the gateway's command callback
            rt.answered(cmd.state_seq)
            CommandSlot.offer(self, cmd)

    real_factory = gateway_main.build_core_factory(gargs, [])

    def factory(publish_state, emit):
        def timed_publish(payload):
            rt.published(box[0].seq)
            publish_state(payload)

        core = real_factory(timed_publish, emit)
        core.slot = TimedSlot()
        box.append(core)
        return core

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    settings, extra = gateway_main.session_settings(NetworkSettings.from_args(gargs).require_secure(), gargs)
    with settings.open_session(extra) as session:
        service = GatewayService(session, Keys(settings.prefix, args.device_id), factory)
        driver = threading.Thread(target=_drive_gateway, args=(service.core, args, rt, stop), daemon=True)
        settle_heap("bench gateway started")  # as `rehab gateway` does
        driver.start()
        try:
            service.run(stop)
        finally:
            service.close()
    return 0


def _drive_gateway(core, args: argparse.Namespace, rt: RoundTrips, stop: threading.Event) -> None:
    """Start an assisted trial, wait for model-backed commands, measure.

    The assist answers states only during a trial, and learns of one from its start event: the
    orchestrator starts this gateway only once its assist is up (its liveliness token, which the
    access control shows the api, not a gateway)."""
    try:
        answer = core.submit("start_trial", {
            "task": "door", "person": "patient-1", "phase": "reproduction", "assist": True, "seed": 1,
            "duration_s": min(600.0, args.warmup_s + args.seconds + 30), "end_on_success": False,
            "session_id": "bench"})  # fmt: skip
        answer.get(timeout=10)
        wait_until(lambda: core.slot.latest is not None and core.slot.latest.model_version > 0, 60,
                   "commands computed with a model", poll_s=0.02)
    except Exception as exc:  # noqa: BLE001 - measure anyway, and say so
        print(f"bench gateway {args.device_id}: {exc}", file=sys.stderr, flush=True)
    trips0: list[int] = []

    def safety(first: int, last: int) -> dict:
        from gateway.trials import assist_measures

        log = core.trials.current or core.trials.get(core.trials.next_id - 1)
        rows = log.view() if log is not None else np.zeros((0, 22))
        rows = rows[(rows[:, 0] >= first) & (rows[:, 0] < last)] if rows.size else rows
        m = assist_measures(rows)
        return {"watchdog_trips": core.safety.watchdog_trips - trips0[0],  # over the window
                "assist_dropouts": m["assist_dropouts"], "watchdog_dropouts": m["watchdog_dropouts"],
                "max_assist_step_n": m["max_assist_step_n"], "window_samples": int(rows.shape[0])}

    def seq_now() -> int:
        if not trips0:  # the first call opens the window: the trips counted from here
            trips0.append(core.safety.watchdog_trips)
        return core.seq

    _window(Path(args.out), seq_now, args.warmup_s, args.seconds, rt, safety)
    stop.set()


# -- roles: the plain-socket floor ------------------------------------------------------------
def _sizes(samples: int = 1) -> tuple[int, int]:
    from wire.messages import encode_command
    from wire.state_batch import ROW, encode_batch

    v = [0.123456789, -0.5, 1e-3]
    state = encode_batch(123456, time.time_ns(), 7, samples, ROW.pack(*range(22)) * samples)
    # A command as the assist sends it: device id, trial, task, a 63-bit sender id, hold time.
    command = encode_command(123456, time.time_ns(), 123456, v, 8, 3, "bench-1", 7, "door", 2**63 - 1, 0.012)
    return len(state), len(command)


def _connect(port: int, hello: bytes) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=_HELLO_TIMEOUT_S)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.settimeout(None)
    sock.sendall(hello)
    return sock


def _read_frames(sock: socket.socket, on_frame) -> None:
    """Call ``on_frame(seq)`` for every frame until the connection closes."""
    buf = b""
    while True:
        data = sock.recv(65536)
        if not data:
            return
        buf += data
        while len(buf) >= _FRAME.size:
            length, seq = _FRAME.unpack_from(buf)
            if len(buf) < length:
                break
            buf = buf[length:]
            on_frame(seq)


def _run_relay(args: argparse.Namespace) -> int:
    """The router's place: pair 'g i' and 'a i' connections and forward bytes both ways."""
    listener = socket.create_server(("127.0.0.1", int(args.connect)))
    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ)
    waiting: dict[bytes, socket.socket] = {}
    peers: dict[socket.socket, socket.socket] = {}
    deadline = time.monotonic() + args.warmup_s + args.seconds + 120
    while time.monotonic() < deadline:
        for key, _ in sel.select(timeout=0.5):
            sock = key.fileobj
            if sock is listener:
                conn, _ = listener.accept()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                hello = conn.recv(16)  # 'g 1\n' / 'a 1\n', sent alone before any frame
                other = waiting.pop(hello[1:], None)
                if other is None:
                    waiting[hello[1:]] = conn
                    continue
                peers[conn], peers[other] = other, conn
                sel.register(conn, selectors.EVENT_READ)
                sel.register(other, selectors.EVENT_READ)
                continue
            data = sock.recv(65536)
            other = peers[sock]
            if not data:  # one pair is done; the others go on
                for s in (sock, other):
                    sel.unregister(s)
                    peers.pop(s, None)
                    s.close()
                continue
            other.sendall(data)
    return 0


def _run_echo(args: argparse.Namespace) -> int:
    """The assist's place: answer every state frame with a command-sized frame naming it."""
    _, command_size = _sizes(_samples(args))
    sock = _connect(int(args.connect), f"a {args.device_id}\n".encode().ljust(16))
    pad = b"\0" * (command_size - _FRAME.size)
    _read_frames(sock, lambda seq: sock.sendall(_FRAME.pack(command_size, seq) + pad))
    return 0


def _samples(args: argparse.Namespace) -> int:
    return max(1, round(RATE_HZ / float(args.stream_rate_hz)))


def _run_device(args: argparse.Namespace) -> int:
    """The gateway's place: a message-sized frame every stream period on absolute deadlines
    (1 ms: per sample), answers timed."""
    state_size, _ = _sizes(_samples(args))
    sock = _connect(int(args.connect), f"g {args.device_id}\n".encode().ljust(16))
    rt = RoundTrips(int((args.warmup_s + args.seconds + 90) * RATE_HZ))
    threading.Thread(target=_read_frames, args=(sock, rt.answered), daemon=True).start()
    pad = b"\0" * (state_size - _FRAME.size)
    _send_paced(args, rt, lambda seq: sock.sendall(_FRAME.pack(state_size, seq) + pad), "the echo's first answer",
                wake_every_sample=False)  # fmt: skip
    sock.close()
    return 0


def _send_paced(args: argparse.Namespace, rt: RoundTrips, send, first_answer: str, wake_every_sample: bool) -> None:
    """A device's sending side on absolute deadlines: ``send(seq)`` every stream period (``seq``
    numbered by sample, as the gateway's messages are), each timed in ``rt``, until the window
    (opened once the first answer came) has been measured. ``wake_every_sample``: wake every
    1 ms whatever the stream rate, as a device loop does (else once per message)."""
    seq = [0]
    done = threading.Event()

    def measure():
        wait_until(lambda: rt.ans_ns.any(), 60, first_answer, poll_s=0.02)
        _window(Path(args.out), lambda: seq[0], args.warmup_s, args.seconds, rt)
        done.set()

    threading.Thread(target=measure, daemon=True).start()
    per_message = _samples(args)
    step = 1 if wake_every_sample else per_message
    next_s = time.perf_counter()
    deadline = time.monotonic() + args.warmup_s + args.seconds + 90
    while not done.is_set() and time.monotonic() < deadline:
        wait = next_s - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        next_s += step / RATE_HZ
        seq[0] += step
        if seq[0] % per_message == 0:
            rt.published(seq[0])
            send(seq[0])


# -- roles: the zenoh floor -------------------------------------------------------------------
# The gateway's and the assist's places on the real bus (their certificates, keys, QoS and
# message sizes), with nothing of the project's between receiving and sending: the CPU and the
# round trip zenoh-python itself costs per pair at this stream rate.
def _floor_settings(args: argparse.Namespace):
    """The settings a service would have on ``--connect`` with its REHAB_TLS_* identity."""
    from wire.network import NetworkSettings, add_network_arguments

    parser = argparse.ArgumentParser()
    add_network_arguments(parser)
    return NetworkSettings.from_args(parser.parse_args(["--connect", args.connect])).require_secure()


def _run_zecho(args: argparse.Namespace) -> int:
    """The assist's place: answer every state message with a command-sized message naming its
    last sample (read from the message's first bytes, as the frame's seq is)."""
    import signal

    import zenoh

    from wire import qos
    from wire.keys import Keys

    _, command_size = _sizes(_samples(args))
    keys = Keys(device_id=args.device_id)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    from contextlib import nullcontext

    from wire.network import assist_link_settings

    settings = _floor_settings(args)
    # p2p: state and commands on the gateway's listener, as `rehab assist --gateway-connect` has them
    link = assist_link_settings(settings, (args.link_endpoint,)) if args.link_endpoint else None
    with settings.open_session() as session, (nullcontext() if link is None else link[0].open_session(link[1])) as linked:
        on = linked if linked is not None else session
        pub = qos.declare_publisher(on, keys.command, "command")
        pad = b"\0" * (command_size - _FRAME.size)

        def on_state(sample) -> None:
            payload = sample.payload.to_bytes()
            _, seq = _FRAME.unpack_from(payload)
            pub.put(_FRAME.pack(command_size, seq) + pad)

        sub = on.declare_subscriber(keys.state, zenoh.handlers.Callback(on_state, indirect=False))
        token = session.liveliness().declare_token(keys.alive("assist", args.device_id))
        stop.wait(args.warmup_s + args.seconds + 120)
        token.undeclare()
        sub.undeclare()
    return 0


def _run_zdevice(args: argparse.Namespace) -> int:
    """The gateway's place: a 1 kHz loop on absolute deadlines that publishes a state-sized
    message every stream period (1: every sample), answers timed on zenoh's network thread."""
    import zenoh

    from wire import qos
    from wire.keys import Keys

    state_size, _ = _sizes(_samples(args))
    keys = Keys(device_id=args.device_id)
    from wire.network import gateway_link_settings

    rt = RoundTrips(int((args.warmup_s + args.seconds + 90) * RATE_HZ))
    settings, extra = _floor_settings(args), {}
    if args.link_endpoint:  # p2p: listening for the echo, as `rehab gateway --assist-listen` does
        settings, extra = gateway_link_settings(settings, (args.link_endpoint,), args.device_id)
    with settings.open_session(extra) as session:
        pub = qos.declare_publisher(session, keys.state, "state")

        def on_command(sample) -> None:
            rt.answered(_FRAME.unpack_from(sample.payload.to_bytes())[1])

        sub = session.declare_subscriber(keys.command, zenoh.handlers.Callback(on_command, indirect=False))
        settle_heap("bench zenoh floor started")
        pad = b"\0" * (state_size - _FRAME.size)
        # the device's loop runs every 1 ms whatever the stream rate
        _send_paced(args, rt, lambda seq: pub.put(_FRAME.pack(state_size, seq) + pad),
                    "the zenoh echo's first answer", wake_every_sample=True)  # fmt: skip
        sub.undeclare()
    return 0


def _zenoh_floor_run(run_dir: Path, n: int, args: argparse.Namespace, rate: float, link: str = "router") -> dict:
    """N floor pairs (zdevice + zecho) on the clinic's secure bus, through one router or (p2p)
    on each zdevice's own listener."""
    from rehab.run_credentials import RunCredentials
    from wire.keys import Keys

    here = run_dir / f"zenoh-floor-{link}-{rate:g}-{n}"
    devices = [f"bench-{i}" for i in range(1, n + 1)]
    port = free_port()
    creds = RunCredentials(here / "pki", devices)
    group = ProcessGroup(here, credentials=creds)
    ep = creds.endpoint(port)
    common = ["--seconds", str(args.seconds), "--warmup-s", str(args.warmup_s), "--stream-rate-hz", f"{rate:g}",
              "--connect", ep]  # fmt: skip
    try:
        router = group.start("router", "router", "--listen", ep, *creds.router_args(), nice=args.nice)
        wait_until(lambda: port_open(port), 30, "the router", check=group.check)
        link_ep = {d: ["--link-endpoint", f"tls/127.0.0.1:{free_port()}"] if link == "p2p" else [] for d in devices}
        echoes = [group.start(f"zecho-{i}", "bench", "loop", "--role", "zecho", "--device-id", d, *common,
                              *link_ep[d], env=creds.env(f"assist-{d}"), nice=args.nice)
                  for i, d in enumerate(devices, 1)]  # fmt: skip
        with creds.settings("api", ep).open_session() as watching:
            for d in devices:
                token = Keys(device_id=d).alive("assist", d)
                wait_until(lambda: any(r.ok is not None for r in watching.liveliness().get(token, timeout=1.0)),
                           60, f"the zenoh echo of {d}", poll_s=0.1, check=group.check)  # fmt: skip
        outs = [here / f"{d}.json" for d in devices]
        for d, o in zip(devices, outs):
            group.start(f"zdevice-{d}", "bench", "loop", "--role", "zdevice", "--device-id", d, "--out", str(o),
                        *common, *link_ep[d], env=creds.env(f"gateway-{d}"), nice=args.nice)  # fmt: skip
        m = _measure(group, {"router": [router], "zecho": echoes}, outs, args.seconds + 60, "zdevice")
        return _summary(m, "zdevice", {"zecho": "per_pair", "router": "shared"}, rate)
    finally:
        group.stop_all(timeout_s=5.0)


# -- orchestration ----------------------------------------------------------------------------
def _model_server(session, signing_key=None):
    """Serve one door model (current + version) the way the learner does, signed with
    ``signing_key`` (the run's model-signing key: an assist on the secure bus refuses unsigned
    models); returns the declarations."""
    from learner import ImpedanceModel
    from learner.model_package import ModelPackage
    from learner.synthetic import door_demonstrations
    from wire.keys import Keys
    from wire.messages import ModelAnnouncement, ModelBlob, encode
    from wire.model_signing import sign_model
    from wire.tasks import HAND_DAMPING_N_S_M, HAND_STIFFNESS_N_M, TASKS

    demos = door_demonstrations(n_trials=3, seed=0, stiffness_n_m=HAND_STIFFNESS_N_M,
                                damping_n_s_m=HAND_DAMPING_N_S_M)  # fmt: skip
    model = ImpedanceModel(n_components=6).fit(demos)
    pkg = ModelPackage("door", TASKS["door"].axes, HAND_STIFFNESS_N_M, HAND_DAMPING_N_S_M,
                       model.to_bytes(), {})
    body, model_id, keys = pkg.to_bytes(), pkg.version_id, Keys()
    version_key = keys.model_version("door", model_id)
    signature = sign_model(signing_key, "door", model_id, 1) if signing_key is not None else b""
    ann = encode(ModelAnnouncement(1, time.time_ns(), "door", model_id, 1, len(body), model.n_components_,
                                   time.time(), version_key, signature))  # fmt: skip
    blob = encode(ModelBlob(1, time.time_ns(), "door", model_id, 1, "application/x-rehab-gmm+msgpack", body,
                            signature))  # fmt: skip
    return [
        session.declare_queryable("rehab/models/*/current", lambda q: q.reply(keys.model_current("door"), ann)),
        session.declare_queryable(version_key, lambda q: q.reply(version_key, blob)),
    ]


def _measure(group: ProcessGroup, procs: dict[str, list], outs: list[Path], timeout_s: float,
             device_role: str) -> dict:  # fmt: skip
    """Wait for every device's window; CPU of the other processes over the same window."""
    wait_until(lambda: all(o.with_suffix(".started").exists() for o in outs), 120, "every window to start",
               poll_s=0.05, check=group.check)  # fmt: skip
    cpu0 = {name: [cpu_seconds(p.popen.pid) for p in ps] for name, ps in procs.items()}
    threads0 = {name: [thread_cpu(p.popen.pid) for p in ps] for name, ps in procs.items()}
    t0 = time.monotonic()
    # The first window to end closes the CPU window of the shared processes (all still busy).
    wait_until(lambda: any(o.exists() for o in outs), timeout_s, "a window to end", poll_s=0.02)
    cpu = {name: [cpu_seconds(p.popen.pid) - c for p, c in zip(ps, cpu0[name])] for name, ps in procs.items()}
    elapsed = time.monotonic() - t0
    threads = {name: [_threads_delta(b, thread_cpu(p.popen.pid), elapsed * RATE_HZ)
                      for p, b in zip(ps, threads0[name])] for name, ps in procs.items()}  # fmt: skip
    wait_until(lambda: all(o.exists() for o in outs), timeout_s, "every window to end", poll_s=0.1)
    results = [json.loads(o.read_text()) for o in outs]
    lat = np.concatenate([np.load(o.with_suffix(".npy")) for o in outs])
    threads[device_role] = [r.get("threads_us_per_cycle", {}) for r in results]
    return {"results": results, "latencies_us": lat, "cpu_s": cpu, "elapsed_s": elapsed, "threads": threads}


def _summary(m: dict, device_role: str, others: dict[str, str], stream_rate_hz: float) -> dict:
    lat, results = m["latencies_us"], m["results"]
    sent = sum(r["sent"] for r in results)
    cycles = [max(r["cycles"], 1) for r in results]
    period_us = 1e6 / stream_rate_hz
    out = {
        "messages": sent, "answered": round(lat.size / max(sent, 1), 5),
        "p50_us": _pct(lat, 50), "p99_us": _pct(lat, 99), "p99_9_us": _pct(lat, 99.9),
        "p99_periods": round(_pct(lat, 99) / period_us, 2) if lat.size else None,
        "within_1ms": round(float(np.sum(lat <= 1000.0)) / max(sent, 1), 5),
        "within_1_period": round(float(np.sum(lat <= period_us)) / max(sent, 1), 5),
        "within_2_periods": round(float(np.sum(lat <= 2 * period_us)) / max(sent, 1), 5),
        "loop_rate_hz": [round(r["cycles"] / r["elapsed_s"], 1) for r in results],
        "cpu_us_per_cycle": {device_role: [round(r["cpu_s"] / c * 1e6, 1) for r, c in zip(results, cycles)]},
    }
    for key in ("watchdog_trips", "assist_dropouts", "watchdog_dropouts", "max_assist_step_n"):
        if all(key in r for r in results):
            out[key] = [r[key] for r in results]
    # The other processes are sampled by the orchestrator over its own window (all pairs busy):
    # one state per pair per 1 ms cycle.
    window_cycles = max(m["elapsed_s"], 1e-9) * RATE_HZ
    for name, kind in others.items():
        cpu = m["cpu_s"][name]
        if kind == "per_pair":
            out["cpu_us_per_cycle"][name] = [round(s / window_cycles * 1e6, 1) for s in cpu]
        else:  # one shared process: per pair-cycle, and its share of a core
            out["cpu_us_per_cycle"][name] = round(sum(cpu) / (window_cycles * len(results)) * 1e6, 1)
            out[f"{name}_core_share"] = round(sum(cpu) / max(m["elapsed_s"], 1e-9), 3)
    # cores per pair: its device process + its per-pair peer + its share of the shared process
    per_cycle = out["cpu_us_per_cycle"]
    shared = sum(v for v in per_cycle.values() if not isinstance(v, list))
    pairs = [sum(v[i] for v in per_cycle.values() if isinstance(v, list)) + shared
             for i in range(len(results))]
    out["cores_per_pair"] = [round(p * RATE_HZ / 1e6, 3) for p in pairs]
    # Where each process's CPU goes, µs per 1 kHz cycle by thread kind (thread_cpu), averaged
    # over the pairs (the shared process: per pair-cycle, as above).
    out["threads_us_per_cycle"] = {
        name: {k: round(sum(t.get(k, 0.0) for t in per) / len(per) / (len(results) if others.get(name) == "shared" else 1), 1)
               for k in sorted({k for t in per for k in t})}
        for name, per in m["threads"].items() if per}  # fmt: skip
    return out


def _pct(lat: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(lat, q)), 1) if lat.size else None


def _zenoh_run(run_dir: Path, n: int, args: argparse.Namespace, rate: float, bus: str,
               link: str = "router") -> dict:  # fmt: skip
    from rehab.run_credentials import RunCredentials
    from wire.keys import Keys
    from wire.network import NetworkSettings

    here = run_dir / f"zenoh-{bus}-{link}-{rate:g}-{n}"
    devices = [f"bench-{i}" for i in range(1, n + 1)]
    port = free_port()
    if bus == "tls":
        creds = RunCredentials(here / "pki", devices)
        group = ProcessGroup(here, credentials=creds)
        ep, router_args = creds.endpoint(port), creds.router_args()
        # the model server below stands in for the learner, with its certificate
        from wire.model_signing import read_signing_key

        settings, watcher = creds.settings("learner", ep), creds.settings("api", ep)
        signing_key = read_signing_key(creds.pki.model_signing_key)
        gateway_env = {d: creds.env(f"gateway-{d}") for d in devices}
    else:
        group = ProcessGroup(here, env={"REHAB_INSECURE": "1"})
        ep, router_args = f"tcp/127.0.0.1:{port}", []
        settings = watcher = NetworkSettings(connect=(ep,), insecure=True)
        signing_key = None
        gateway_env = {d: {} for d in devices}
    common = ["--seconds", str(args.seconds), "--warmup-s", str(args.warmup_s), "--stream-rate-hz", f"{rate:g}"]
    # p2p: each gateway listens for its assist (--assist-listen), the assist connects there.
    link_ep = {d: f"tls/127.0.0.1:{free_port()}" for d in devices} if link == "p2p" else {}
    assist_link = {d: ["--gateway-connect", link_ep[d]] if d in link_ep else [] for d in devices}
    gateway_link = {d: ["--link-endpoint", link_ep[d]] if d in link_ep else [] for d in devices}
    try:
        router = group.start("router", "router", "--listen", ep, *router_args, nice=args.nice)
        wait_until(lambda: port_open(port), 30, "the router", check=group.check)
        with settings.open_session() as session:
            served = _model_server(session, signing_key)
            assists = [group.start(f"assist-{i}", "assist", "--device-id", f"bench-{i}", "--connect", ep,
                                   "--log-level", "WARNING", *assist_link[f"bench-{i}"], nice=args.nice)
                       for i in range(1, n + 1)]  # fmt: skip
            with watcher.open_session() as watching:
                for d in devices:
                    token = Keys(settings.prefix, d).alive("assist", d)
                    wait_until(lambda: any(r.ok is not None for r in watching.liveliness().get(token, timeout=1.0)),
                               60, f"the assist of {d}", poll_s=0.1, check=group.check)  # fmt: skip
            outs = [here / f"bench-{i}.json" for i in range(1, n + 1)]
            gateways = [group.start(f"gateway-{i}", "bench", "loop", "--role", "gateway", "--device-id",
                                    f"bench-{i}", "--connect", ep, "--out", str(o), *common,
                                    *gateway_link[f"bench-{i}"], env=gateway_env[f"bench-{i}"], nice=args.nice)
                        for i, o in enumerate(outs, 1)]  # fmt: skip
            m = _measure(group, {"router": [router], "assist": assists}, outs, args.seconds + 60, "gateway")
            assert len(gateways) == n and served  # kept alive (declarations) until here
        return _summary(m, "gateway", {"assist": "per_pair", "router": "shared"}, rate)
    finally:
        group.stop_all(timeout_s=5.0)


def _socket_run(run_dir: Path, n: int, args: argparse.Namespace, rate: float) -> dict:
    group = ProcessGroup(run_dir / f"socket-{rate:g}-{n}")
    port = str(free_port())
    common = ["--seconds", str(args.seconds), "--warmup-s", str(args.warmup_s), "--connect", port,
              "--stream-rate-hz", f"{rate:g}"]  # fmt: skip
    try:
        relay = group.start("relay", "bench", "loop", "--role", "relay", *common, nice=args.nice)
        wait_until(lambda: port_open(int(port)), 30, "the relay", check=group.check)
        echoes = [group.start(f"echo-{i}", "bench", "loop", "--role", "echo", "--device-id", str(i), *common,
                              nice=args.nice)
                  for i in range(1, n + 1)]  # fmt: skip
        outs = [run_dir / f"socket-{rate:g}-{n}" / f"device-{i}.json" for i in range(1, n + 1)]
        for i, o in enumerate(outs, 1):
            group.start(f"device-{i}", "bench", "loop", "--role", "device", "--device-id", str(i),
                        "--out", str(o), *common, nice=args.nice)  # fmt: skip
        m = _measure(group, {"relay": [relay], "echo": echoes}, outs, args.seconds + 60, "device")
        return _summary(m, "device", {"echo": "per_pair", "relay": "shared"}, rate)
    finally:
        group.stop_all(timeout_s=5.0)


def _ratios(z: dict, s: dict) -> dict:
    """``z / s`` of the latency percentiles, the shares answered in time and the CPU per pair."""
    def ratio(a, b):
        return round(a / b, 2) if a is not None and b else None

    return {"p50": ratio(z["p50_us"], s["p50_us"]), "p99": ratio(z["p99_us"], s["p99_us"]),
            "p99_9": ratio(z["p99_9_us"], s["p99_9_us"]), "within_1ms": ratio(z["within_1ms"], s["within_1ms"]),
            "within_1_period": ratio(z["within_1_period"], s["within_1_period"]),
            "cores_per_pair": ratio(sum(z["cores_per_pair"]), sum(s["cores_per_pair"]))}


def _nice_granted(nice: int) -> int:
    """The niceness a process started at ``nice`` gets here (nice(1) runs it at the ordinary one
    where the raise is not permitted): what the measured processes ran at."""
    if not nice:
        return 0
    out = subprocess.run(["nice", "-n", str(nice), "nice"], capture_output=True, text=True, timeout=10)
    try:
        return int(out.stdout.strip())
    except ValueError:
        return os.nice(0)


def _orchestrate(args: argparse.Namespace) -> int:
    try:
        pairs = [int(p) for p in str(args.pairs).split(",") if p.strip()]
        rates = [float(r) for r in str(args.stream_rate_hz).split(",") if r.strip()]
        buses = [b.strip() for b in str(args.bus).split(",") if b.strip()]
        links = [k.strip() for k in str(args.link).split(",") if k.strip()]
        floors = [f.strip() for f in str(args.floor).split(",") if f.strip()]
        if not floors or any(f not in ("socket", "zenoh") for f in floors):
            raise ValueError
        if not buses or any(b not in ("tls", "tcp") for b in buses):
            raise ValueError
        if not links or any(k not in ("router", "p2p") for k in links) or ("p2p" in links and "tls" not in buses):
            raise ValueError
        if not pairs or any(p < 1 or p > 16 for p in pairs) or not 1 <= args.seconds <= 600 \
                or not rates or any(r <= 0 or r > RATE_HZ or RATE_HZ % r for r in rates):  # fmt: skip
            raise ValueError
    except ValueError:
        print(f"rehab bench loop: --pairs {args.pairs!r} must be integers in 1..16, --seconds in "
              f"[1, 600] (got {args.seconds}), --stream-rate-hz divisors of 1000 "
              f"(got {args.stream_rate_hz!r}), --bus a list of tls,tcp (got {args.bus!r}), --link a list of "
              f"router,p2p, p2p with tls only (got {args.link!r}), --floor a list of socket,zenoh "
              f"(got {args.floor!r})", file=sys.stderr)  # fmt: skip
        return 2
    run_dir = Path(tempfile.mkdtemp(prefix="rehab-bench-loop-"))
    report = {"benchmark": "state->command round trip, 1 kHz device loop, measured at the gateway",
              "seconds": args.seconds, "warmup_s": args.warmup_s, "rate_hz": RATE_HZ,
              "host": {"cpus": os.cpu_count(), "loadavg_start": list(os.getloadavg()),
                       "nice": {"asked": args.nice, "granted": _nice_granted(args.nice)}},
              "runs": []}  # fmt: skip
    try:
        for rate in rates:
            for n in pairs:
                # "tls", "tcp": through the router; "tls-p2p": the direct gateway<->assist link
                variants = [(bus, link) for link in links for bus in buses if link == "router" or bus == "tls"]
                z = {(bus if link == "router" else f"{bus}-{link}"): _zenoh_run(run_dir, n, args, rate, bus, link)
                     for bus, link in variants}  # fmt: skip
                entry = {"stream_rate_hz": rate, "pairs": n, "zenoh": z}
                if "socket" in floors:
                    s = entry["socket"] = _socket_run(run_dir, n, args, rate)
                    entry["zenoh_vs_socket"] = {name: _ratios(z[name], s) for name in z}
                if "zenoh" in floors:
                    # what zenoh-python alone costs on the same secure bus and path ("tls": through
                    # the router, "tls-p2p": the direct link), and the system over it
                    floor = entry["zenoh_floor"] = {
                        ("tls" if link == "router" else "tls-p2p"): _zenoh_floor_run(run_dir, n, args, rate, link)
                        for link in links}  # fmt: skip
                    entry["system_vs_zenoh_floor"] = {name: _ratios(z[name], floor[name]) for name in z if name in floor}
                if "tls" in z and "tcp" in z:
                    entry["tls_vs_tcp"] = _ratios(z["tls"], z["tcp"])
                if "tls" in z and "tls-p2p" in z:
                    entry["p2p_vs_router"] = _ratios(z["tls-p2p"], z["tls"])
                report["runs"].append(entry)
    except (TimeoutError, ServiceDied) as exc:
        report["error"] = str(exc)
    report["host"]["loadavg_end"] = list(os.getloadavg())
    if args.keep_logs:
        report["run_dir"] = str(run_dir)
    else:
        import shutil

        shutil.rmtree(run_dir, ignore_errors=True)
    print(json.dumps(report, indent=2))
    return 1 if "error" in report else 0


def run(args: argparse.Namespace) -> int:
    """Entry point of ``rehab bench loop`` (and of its internal roles)."""
    roles = {"gateway": _run_gateway, "relay": _run_relay, "device": _run_device, "echo": _run_echo,
             "zdevice": _run_zdevice, "zecho": _run_zecho}
    if args.role is not None:
        return roles[args.role](args)
    return _orchestrate(args)
