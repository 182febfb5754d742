"""UDP bridge to a real HD2 driven by a Quanser QUARC model, and a fake peer that speaks it.

Frame format (all fields IEEE-754 little-endian float64, so a QUARC "Stream Send/Receive"
block can pack/unpack them as a plain double vector; integers travel as exact doubles < 2^53):

Device → gateway, 19 doubles = 152 bytes::

    [0] magic  = 1212428883.0  (0x48443253, "HD2S")
    [1] version = 1.0
    [2] seq            frame counter of the device model (increments by 1 each sample)
    [3] time_s         device model time, s (strictly increasing from one sample to the next)
    [4:7]   position_m          end-effector position x, y, z
    [7:10]  velocity_m_s
    [10:13] acceleration_m_s2
    [13:16] force_n             force the hand applies to the robot (force sensor)
    [16:19] applied_force_n     force the motors actually apply

Gateway → device, 7 doubles = 56 bytes::

    [0] magic  = 1212428867.0  (0x48443243, "HD2C")
    [1] version = 1.0
    [2] seq            command counter (strictly increasing; restarts at 1 with the gateway)
    [3:6] force_n      total robot force to apply, N
    [6] flags          wire.StateFlags bits of the cycle (ESTOP_LATCHED etc.), informative

A frame is *valid* when it has the right size, magic and version and only finite values.
Addresses: the device sends its state frames FROM the address the gateway sends commands TO
(``--udp-peer`` host:port: one socket bound to that port, both ways); the gateway sends from
its ``--udp-listen`` address. Each side drops, and counts, frames from any other sender.

Gateway side (:class:`UdpDevice`, all times on the gateway's own monotonic clock):

* a valid frame from the peer is a new sample only if it *advances*: seq AND time_s strictly
  greater than the last accepted sample's; otherwise it is dropped and counted
  (``stale_frames``: seq not advancing; ``clock_frames``: seq advancing, time_s not);
* no new sample for ``timeout_s`` (20 ms) -> ``read()`` raises DeviceFault naming the cause
  (silence, garbage, frozen or backwards clock): a device whose clock stops must not keep
  receiving the last force;
* restart: a rebooted device restarts seq at 0, which is "not advancing" — so a restart is
  only accepted after the timeout fault fired: the first valid frame after a fault re-baselines
  (it is not served), the next advancing one is served and ends the fault;
* ``zero_force()`` sends a zero-force frame at once (the core calls it on every device fault
  and at shutdown); best effort: the device's own watchdog is the guarantee.

What the REAL HD2 side (the QUARC model) MUST do — :class:`FakeHD2Peer` enforces the same:

1. Watchdog: if no valid, accepted command frame arrived for 20 ms (its own clock), command
   zero motor force at once. Frames with a wrong size/magic/version, non-finite values, from
   another sender or with a non-advancing seq do NOT reset the watchdog. No ramp: zero motor
   force is the HD2's safe state.
2. Accept command frames only from the configured gateway address (host AND port).
3. Reject command frames whose seq does not exceed the last accepted one. After its watchdog
   fired, the next valid frame re-baselines seq (a restarted gateway starts again at 1) and is
   not applied; the following advancing frame is.
4. Clamp each axis to its own motor limit, whatever the gateway commands.
5. Send state frames every sample with seq + 1 and a strictly increasing time_s; never resend
   an old sample (the gateway treats repeats as a frozen device and faults after 20 ms).
6. The gateway sends a zero-force frame (seq advancing, so applied like any command) on every
   device fault it detects and at shutdown; the device must never rely on it (it may be lost).
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from gateway.device import DeviceReading
from gateway.errors import DeviceFault

STATE_MAGIC = float(0x48443253)
COMMAND_MAGIC = float(0x48443243)
VERSION = 1.0
STATE_FRAME = struct.Struct("<19d")
COMMAND_FRAME = struct.Struct("<7d")
ZERO3 = (0.0, 0.0, 0.0)
#: Datagrams read per poll at most: a flood (foreign or not) must not starve the 1 kHz loop;
#: what is left is read next cycle, and if real frames drown the timeout turns it into a fault.
MAX_DRAIN = 128


def pack_state(seq: int, time_s: float, position_m, velocity_m_s, acceleration_m_s2,
               force_n, applied_force_n) -> bytes:  # fmt: skip
    """A device→gateway frame."""
    return STATE_FRAME.pack(STATE_MAGIC, VERSION, float(seq), time_s, *position_m, *velocity_m_s,
                            *acceleration_m_s2, *force_n, *applied_force_n)  # fmt: skip


def unpack_state(frame: bytes) -> tuple:
    """The 19 doubles of a device→gateway frame; ValueError names the defect."""
    if len(frame) != STATE_FRAME.size:
        raise ValueError(f"state frame of {len(frame)} bytes, expected {STATE_FRAME.size}")
    values = STATE_FRAME.unpack(frame)
    if values[0] != STATE_MAGIC or values[1] != VERSION:
        raise ValueError(f"state frame magic/version {values[0]!r}/{values[1]!r}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError("state frame holds NaN/inf")
    return values


def pack_command(seq: int, force_n, flags: int = 0) -> bytes:
    """A gateway→device frame."""
    return COMMAND_FRAME.pack(COMMAND_MAGIC, VERSION, float(seq), *force_n, float(flags))


def unpack_command(frame: bytes) -> tuple[int, tuple[float, float, float], int]:
    """(seq, force_n, flags) of a gateway→device frame; ValueError names the defect."""
    if len(frame) != COMMAND_FRAME.size:
        raise ValueError(f"command frame of {len(frame)} bytes, expected {COMMAND_FRAME.size}")
    values = COMMAND_FRAME.unpack(frame)
    if values[0] != COMMAND_MAGIC or values[1] != VERSION:
        raise ValueError(f"command frame magic/version {values[0]!r}/{values[1]!r}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError("command frame holds NaN/inf")
    return int(values[2]), (values[3], values[4], values[5]), int(values[6])


def resolve(address: tuple[str, int]) -> tuple[str, int]:
    """(IPv4 address, port) of ``address`` — what ``recvfrom`` reports for that sender."""
    host, port = address
    return socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][:2]


def _udp_socket(bind: tuple[str, int]) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(bind)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock


class UdpDevice:
    """``HapticDevice`` over the UDP frames above (see the module doc for the rules).

    ``read`` serves the newest advancing sample from ``peer``; none for ``timeout_s`` s of
    ``clock`` (the gateway's monotonic clock, s) raises DeviceFault. Counters (attributes, all
    cumulative): ``frames`` valid frames from the peer, ``samples`` new samples accepted,
    ``stale_frames``, ``clock_frames``, ``foreign_frames``, ``invalid_frames``,
    ``lost_frames`` (seq gaps), ``rebaselines``, ``timeouts`` (fault episodes),
    ``zero_frames_sent``, ``send_errors``; :meth:`counters` gives them as a dict.
    """

    COUNTERS = ("frames", "samples", "stale_frames", "clock_frames", "foreign_frames",
                "invalid_frames", "lost_frames", "rebaselines", "timeouts", "zero_frames_sent",
                "send_errors")  # fmt: skip

    def __init__(self, bind: tuple[str, int], peer: tuple[str, int], timeout_s: float = 0.02,
                 clock=time.monotonic) -> None:  # fmt: skip
        self.peer = resolve(peer)
        self.timeout_s = timeout_s
        self.clock = clock
        self.sock = _udp_socket(bind)
        self.address = self.sock.getsockname()
        self._force, self._flags, self._seq, self._closed = [0.0, 0.0, 0.0], 0, 0, False
        self._reading: DeviceReading | None = None
        self._base: tuple[int, float] | None = None  # (seq, time_s) of the last accepted frame
        self._faulted = True  # until the first sample; set again by every timeout
        self._last_sample_t = clock()
        self._last_valid_t: float | None = None
        self._reject, self._reject_t = "", 0.0  # why the last valid frame was refused, its time_s
        self._held_t = math.nan  # time_s of the last accepted frame (kept across faults)
        for name in self.COUNTERS:
            setattr(self, name, 0)

    def counters(self) -> dict[str, int]:
        """The cumulative counters by attribute name."""
        return {name: getattr(self, name) for name in self.COUNTERS}

    def poll(self) -> None:
        """Take the frames waiting on the socket (at most MAX_DRAIN)."""
        for _ in range(MAX_DRAIN):
            try:
                frame, sender = self.sock.recvfrom(512)
            except OSError:  # nothing waiting (BlockingIOError), or an ICMP error surfaced
                return
            if sender[:2] != self.peer:
                self.foreign_frames += 1  # not even parsed: nobody else may drive our state
                continue
            try:
                v = unpack_state(frame)
            except ValueError:
                self.invalid_frames += 1
                continue
            self.frames += 1
            self._last_valid_t = now = self.clock()
            seq, t = int(v[2]), v[3]
            if self._base is None:  # first frame, or first after a fault (maybe a reboot)
                self._base, self._held_t = (seq, t), t
                self.rebaselines += 1
                continue  # not served: one frame cannot show that the device is advancing
            base_seq, base_t = self._base
            if seq <= base_seq:
                self.stale_frames += 1
                self._reject, self._reject_t = "seq", t
                continue
            if not t > base_t:
                self.clock_frames += 1
                self._reject, self._reject_t = "time", t
                continue
            self.lost_frames += seq - base_seq - 1
            self._base, self._held_t = (seq, t), t
            self.samples += 1
            self._last_sample_t, self._reject = now, ""
            self._faulted = False
            self._reading = DeviceReading(
                t, np.array(v[4:7]), np.array(v[7:10]), np.array(v[10:13]),
                np.array(v[13:16]), np.array(v[16:19]),
            )  # fmt: skip

    def read(self) -> DeviceReading:
        """The newest sample; DeviceFault if none advanced for ``timeout_s``."""
        self.poll()
        now = self.clock()
        if not self._faulted and now - self._last_sample_t <= self.timeout_s:
            return self._reading
        if not self._faulted:  # a new fault episode: the next valid frame re-baselines
            self._faulted = True
            self.timeouts += 1
            self._base = None
        raise DeviceFault(self._cause(now))

    def _cause(self, now: float) -> str:
        ms = f"{(now - self._last_sample_t) * 1e3:.0f} ms"
        if self._last_valid_t is None or now - self._last_valid_t > self.timeout_s:
            return (f"no valid UDP state frame from {self.peer[0]}:{self.peer[1]} for {ms} "
                    f"(timeout {self.timeout_s * 1e3:g} ms; {self.invalid_frames} invalid, "
                    f"{self.foreign_frames} foreign frames so far)")  # fmt: skip
        if not self._reject:  # valid frames, none rejected: only the baseline frame came
            return f"one UDP state frame from {self.peer[0]}:{self.peer[1]}, waiting for the next"
        held = self._held_t
        if self._reject == "time" and self._reject_t < held:
            return f"device clock went backwards: t={self._reject_t:.6f} s after t={held:.6f} s"
        which = "time_s (seq advancing)" if self._reject == "time" else "seq and time_s"
        return f"device clock frozen at t={held:.6f} s: {which} not advancing for {ms}"

    def apply_force(self, force_n) -> None:
        """Total robot force (3,) N, sent by the next ``step``."""
        self._force = [float(force_n[0]), float(force_n[1]), float(force_n[2])]

    def step(self) -> None:
        """Send the command frame of this cycle; DeviceFault if the send fails."""
        self._seq += 1
        try:
            self.sock.sendto(pack_command(self._seq, self._force, self._flags), self.peer)
        except OSError as exc:
            raise DeviceFault(f"UDP send to {self.peer} failed: {exc}") from exc

    def prepare(self, task, params) -> None:
        """Nothing to ready: the person at a real HD2 is real, and its clock runs on."""

    def zero_force(self) -> None:
        """Command zero force and send it NOW (device fault, shutdown). Never raises."""
        self._force = [0.0, 0.0, 0.0]
        self._seq += 1
        try:
            self.sock.sendto(pack_command(self._seq, ZERO3, self._flags), self.peer)
            self.zero_frames_sent += 1
        except OSError:  # closed socket, no route: the device's own watchdog zeroes it
            self.send_errors += 1

    def close(self) -> None:
        """Send one zero-force frame and close the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.zero_force()
        self.sock.close()


@dataclass
class FakeHD2State:
    """The emulator's point mass (3 axes) and the "hand" holding it."""

    mass_kg: float = 1.3
    damping_n_s_m: float = 2.0
    hand_stiffness_n_m: float = 50.0
    hand_amplitude_m: float = 0.05
    hand_period_s: float = 4.0


class FakeHD2Peer:
    """A UDP device emulator enforcing the device-side rules of the module doc.

    A 3-axis point mass held by a spring "hand" that moves slowly along x, sending state frames
    at ``rate_hz`` to ``gateway`` and applying the accepted command force clamped to
    ``max_force_n`` (N per axis), zeroed by its ``watchdog_s`` watchdog. Usable in tests and as
    ``rehab gateway --device udp --fake-peer``.

    What it does: ``applied_force`` (the motors now), ``last_force`` (last accepted command,
    before the clamp), ``last_seq``; counters ``commands`` (accepted), ``zero_commands``
    (accepted, all-zero force), ``invalid_commands``, ``foreign_commands``, ``stale_commands``,
    ``rebaselines``, ``clamped_commands``, ``watchdog_zeroings``, ``sent`` (datagrams sent),
    ``ticks`` (periods run).

    Fault injection (attributes a test flips from its thread): ``silent`` (send nothing),
    ``freeze_clock`` (resend the last frame: seq and time_s frozen), ``garbage`` (a list of
    byte strings sent in turn instead of the state frames); ``send_raw`` sends one datagram.
    """

    def __init__(self, bind: tuple[str, int], gateway: tuple[str, int], rate_hz: float = 1000.0,
                 params: FakeHD2State | None = None, watchdog_s: float = 0.02,
                 max_force_n=(20.0, 20.0, 20.0), clock=time.monotonic) -> None:  # fmt: skip
        self.gateway = resolve(gateway)
        self.period_s = 1.0 / rate_hz
        self.p = params or FakeHD2State()
        self.watchdog_s = watchdog_s
        self.max_force_n = tuple(float(m) for m in max_force_n)
        self.clock = clock
        self.sock = _udp_socket(bind)
        self.address = self.sock.getsockname()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-hd2", daemon=True)
        self.silent = self.freeze_clock = False
        self.garbage: list[bytes] = []
        self.applied_force = self.last_force = ZERO3
        self.last_seq: int | None = None  # None: the next valid command re-baselines
        self._last_cmd_t: float | None = None  # None: watchdog not armed
        self.commands = self.zero_commands = self.invalid_commands = self.foreign_commands = 0
        self.stale_commands = self.rebaselines = self.clamped_commands = 0
        self.watchdog_zeroings = self.sent = self.ticks = 0

    def start(self) -> "FakeHD2Peer":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.sock.close()

    def send_raw(self, frame: bytes) -> None:
        """One datagram from the peer's own address to the gateway (tests: garbage, replays)."""
        try:
            self.sock.sendto(frame, self.gateway)
        except OSError:
            pass

    def poll(self) -> tuple[float, float, float]:
        """Take the waiting commands, run the watchdog; the force the motors apply now (N)."""
        now = self.clock()
        for _ in range(MAX_DRAIN):
            try:
                frame, sender = self.sock.recvfrom(512)
            except OSError:  # nothing waiting (BlockingIOError), or an ICMP error surfaced
                break
            if sender[:2] != self.gateway:
                self.foreign_commands += 1
                continue
            try:
                seq, force, _ = unpack_command(frame)
            except ValueError:
                self.invalid_commands += 1
                continue
            if self.last_seq is None:  # first ever or first after a watchdog trip
                self.last_seq = seq
                self.rebaselines += 1
                continue
            if seq <= self.last_seq:
                self.stale_commands += 1
                continue
            self.last_seq = seq
            self._last_cmd_t = now
            self.commands += 1
            self.last_force = force
            self.zero_commands += force == ZERO3
            clamped = tuple(max(-m, min(m, f)) for f, m in zip(force, self.max_force_n))
            self.clamped_commands += clamped != force
            self.applied_force = clamped
        if self._last_cmd_t is not None and now - self._last_cmd_t >= self.watchdog_s:
            self._last_cmd_t = None
            self.last_seq = None
            self.watchdog_zeroings += 1
            self.applied_force = ZERO3
        return self.applied_force

    def _run(self) -> None:
        p, dt = self.p, self.period_s
        x, v = [0.0] * 3, [0.0] * 3
        t, seq = 0.0, 0
        frozen: bytes | None = None
        deadline = time.monotonic()
        while not self._stop.is_set():
            robot = self.poll()
            self.ticks += 1
            target = p.hand_amplitude_m * math.sin(2 * math.pi * t / p.hand_period_s)
            hand = [p.hand_stiffness_n_m * ((target if i == 0 else 0.0) - x[i]) for i in range(3)]
            acc = [(hand[i] + robot[i] - p.damping_n_s_m * v[i]) / p.mass_kg for i in range(3)]
            frame = pack_state(seq, t, x, v, acc, hand, robot)
            # freeze_clock: the physics runs on, the frames stop advancing (the last one repeats)
            frozen = (frozen or frame) if self.freeze_clock else None
            frame = frozen or frame
            if garbage := self.garbage:  # one read: a test may swap the list meanwhile
                frame = garbage[self.ticks % len(garbage)]
            if not self.silent:
                try:
                    self.sock.sendto(frame, self.gateway)
                    self.sent += 1
                except OSError:
                    pass
            for i in range(3):
                v[i] += dt * acc[i]
                x[i] += dt * v[i]
            t += dt
            seq += 1
            deadline += dt
            wait = deadline - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.05:
                deadline = time.monotonic()
