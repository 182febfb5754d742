"""The UDP bridge against the fake HD2 peer over 127.0.0.1 (in process), and `--device udp`.

The fault-injection tests run the real gateway process on ``--device udp`` with THIS test
process as its HD2 (a :class:`FakeHD2Peer` bound to the ``--udp-peer`` address), so what the
gateway sends to the motors is seen where the motors would see it.
"""

from __future__ import annotations

import itertools
import math
import re
import socket
import struct
import time

import pytest

from gateway.udp_bridge import (
    STATE_MAGIC, FakeHD2Peer, UdpDevice, pack_command, pack_state,
)  # fmt: skip
from tests.integration.conftest import wait_for
from wire import FaultEvent, Keys, decode, decode_states, rpc

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

Z3 = (0.0, 0.0, 0.0)
_RIG_IDS = itertools.count(1)
GARBAGE = [
    b"junk",
    b"\x00" * 152,
    pack_state(1, 0.0, (math.nan, 0, 0), Z3, Z3, Z3, Z3),
    struct.pack("<19d", STATE_MAGIC, 2.0, *[0.0] * 17),  # a future version
    pack_command(1, (1.0, 0.0, 0.0)),  # a command frame sent the wrong way
]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_udp_device_reads_the_fake_peer_and_its_force_arrives():
    gw, dev = ("127.0.0.1", free_udp_port()), ("127.0.0.1", free_udp_port())
    peer = FakeHD2Peer(bind=dev, gateway=gw).start()
    device = UdpDevice(bind=gw, peer=dev)
    try:
        def reading():
            try:
                return device.read()
            except Exception:  # noqa: BLE001 - DeviceFault until the first frames
                return None

        first = wait_for(reading, 5, 0.005, "a first UDP frame")
        # Exchange frames until a hundred went each way (a count, not a rate: a starved host
        # only takes longer; the bound is generous).
        deadline = time.monotonic() + 30.0
        while (device.samples <= 100 or peer.commands <= 100) and time.monotonic() < deadline:
            reading()
            device.apply_force((1.5, 0.0, -0.5))
            device.step()
            time.sleep(0.001)
        last = wait_for(reading, 5, 0.005, "a UDP frame")
        assert last.time_s > first.time_s and device.samples > 100
        assert peer.commands > 100 and peer.last_force == (1.5, 0.0, -0.5)
        wait_for(lambda: reading() is not None and reading().applied_force_n.tolist()
                 == [1.5, 0.0, -0.5], 2, 0.005, "the force applied by the peer")  # fmt: skip
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
            other.sendto(b"junk", gw)
        wait_for(lambda: (reading(), device.foreign_frames)[1] >= 1, 2, what="foreign counted")
        peer.send_raw(b"junk")
        wait_for(lambda: (reading(), device.invalid_frames)[1] >= 1, 2, what="junk counted")
    finally:
        device.close()
        peer.stop()


def test_gateway_process_with_udp_fake_peer(start_service, zsession):
    keys = Keys("rehab", "hd2-udp")
    states = []
    sub = zsession.declare_subscriber(keys.state, lambda s: states.append(s.payload.to_bytes()))
    proc = start_service("gateway", "--device", "udp", "--fake-peer", "--device-id", "hd2-udp",
                         "--udp-listen", f"127.0.0.1:{free_udp_port()}",
                         "--udp-peer", f"127.0.0.1:{free_udp_port()}", name="gateway-udp")  # fmt: skip
    wait_for(lambda: len(states) > 500 or not proc.alive(), 30, what="udp gateway states")
    assert proc.alive(), proc.output()
    s = decode_states(states[-1])[-1]
    assert s.device_time_s > 0.2
    sub.undeclare()


# -- fault injection on the UDP path, with the gateway process -------------------------------


class HD2Rig:
    """A ``rehab gateway --device udp`` process whose HD2 is a FakeHD2Peer in this process."""

    def __init__(self, start_service, zsession, device_id: str) -> None:
        self.zsession = zsession
        self.gw, self.dev = ("127.0.0.1", free_udp_port()), ("127.0.0.1", free_udp_port())
        self.peer = FakeHD2Peer(bind=self.dev, gateway=self.gw).start()
        self.keys = Keys("rehab", device_id)
        self.states: list[bytes] = []
        self.faults: list[FaultEvent] = []
        self._subs = [
            zsession.declare_subscriber(self.keys.state,
                                        lambda s: self.states.append(s.payload.to_bytes())),
            zsession.declare_subscriber(self.keys.fault, lambda s: self.faults.append(
                decode(s.payload.to_bytes(), FaultEvent))),
        ]  # fmt: skip
        self.proc = start_service(
            "gateway", "--device", "udp", "--device-id", device_id,
            "--udp-listen", f"{self.gw[0]}:{self.gw[1]}",
            "--udp-peer", f"{self.dev[0]}:{self.dev[1]}", name=f"gateway-{device_id}",
        )  # fmt: skip

    def nonzero_commands(self) -> int:
        return self.peer.commands - self.peer.zero_commands

    def wait_healthy(self, n: int = 200) -> None:
        """States published and non-zero commands (the door's preload) reaching the peer."""
        s0, c0 = len(self.states), self.nonzero_commands()
        wait_for(lambda: (len(self.states) > s0 + n and self.nonzero_commands() > c0 + n)
                 or not self.proc.alive(), 30, what="states and force commands")  # fmt: skip
        assert self.proc.alive(), self.proc.output()
        # The idle door renders its preload: the gateway commands a non-zero force, so a zero
        # frame at the peer can only come from the fault handling.
        wait_for(lambda: self.peer.last_force != Z3, 5, 0.005, "a non-zero (preload) command")

    def device_faults(self, since_ns: int, active: bool = True) -> list[FaultEvent]:
        return [f for f in list(self.faults) if f.reason == "device" and f.active == active
                and f.stamp_ns >= since_ns]  # fmt: skip

    def wait_ticks(self, n: int) -> None:
        """Let ``n`` periods of the peer go by."""
        t0 = self.peer.ticks
        wait_for(lambda: self.peer.ticks >= t0 + n, 10, 0.005, f"{n} peer periods")

    def status_extra(self) -> dict:
        return rpc.call(self.zsession, self.keys.control, "status", {})["extra"]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.peer.stop()


@pytest.fixture
def rig(start_service, zsession):
    r = HD2Rig(start_service, zsession, f"hd2-fi{next(_RIG_IDS)}")
    yield r
    r.close()


def _silent(peer: FakeHD2Peer, on: bool) -> None:
    peer.silent = on


def _frozen(peer: FakeHD2Peer, on: bool) -> None:
    peer.freeze_clock = on


def _garbage(peer: FakeHD2Peer, on: bool) -> None:
    peer.garbage = list(GARBAGE) if on else []


# The gateway core has its own device-clock stall check with the same 20 ms as UdpDevice's
# timeout: when the frames stop, whichever fires first names the fault — both are "device".
_SILENCE = r"no valid UDP state frame|device clock frozen"


@pytest.mark.parametrize("inject, cause", [
    (_silent, _SILENCE),
    (_frozen, r"device clock frozen"),
    (_garbage, _SILENCE),
], ids=["silent", "frozen", "garbage"])  # fmt: skip
def test_device_fault_on_the_udp_path_sends_zero_force_and_recovers(rig, inject, cause):
    peer = rig.peer
    rig.wait_healthy()
    t0, z0 = time.time_ns(), peer.zero_commands
    inject(peer, True)
    faults = wait_for(lambda: rig.device_faults(t0), 10, what="a device fault on zenoh")
    assert re.search(cause, faults[0].detail), faults[0].detail
    # The zero frame is sent by the gateway at the fault (device.zero_force), not left to the
    # peer's watchdog: without it the last command the peer received would be the preload.
    wait_for(lambda: peer.zero_commands > z0, 5, what="a zero-force frame at the peer")
    assert peer.last_force == Z3 and peer.applied_force == Z3
    # While the device is faulted nothing but zero is commanded — in particular a frozen
    # device's repeated frame, re-baselined after the fault, is never served again.
    nonzero = rig.nonzero_commands()
    rig.wait_ticks(100)
    assert rig.nonzero_commands() == nonzero and peer.applied_force == Z3
    assert rig.proc.alive(), rig.proc.output()
    # Recovery: advancing frames again -> states again, and the preload is commanded again.
    s1 = len(rig.states)
    inject(peer, False)
    wait_for(lambda: rig.nonzero_commands() > nonzero + 50, 10, what="force commands again")
    wait_for(lambda: len(rig.states) > s1 + 50, 10, what="states again")
    times = [s.device_time_s for b in rig.states[s1:] for s in decode_states(b)]
    assert times[-1] > times[0]


def test_a_second_sender_cannot_drive_the_gateway(rig):
    peer = rig.peer
    rig.wait_healthy()
    t0, s0, c0 = time.time_ns(), len(rig.states), rig.nonzero_commands()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as intruder:
        intruder.bind(("127.0.0.1", 0))
        # Far ahead in seq and time, at a position the real peer never reaches: if the gateway
        # took these, it would publish them and the real peer's frames would all be "stale".
        for i in range(300):
            intruder.sendto(pack_state(10**6 + i, 1000.0 + i * 1e-3, (0.5, 0.5, 0.5), Z3, Z3,
                                       Z3, Z3), rig.gw)  # fmt: skip
            if i % 10 == 9:
                time.sleep(0.001)
        for frame in GARBAGE:
            intruder.sendto(frame, rig.gw)
    s1 = len(rig.states)
    wait_for(lambda: len(rig.states) > s1 + 200, 10, what="states after the intrusion")
    states = [s for b in rig.states[s0:] for s in decode_states(b)]
    assert max(abs(s.position_m[1]) for s in states) < 0.1
    assert max(abs(s.position_m[2]) for s in states) < 0.1
    assert max(s.device_time_s for s in states) < 900.0
    # A starved test process can leave a real 20 ms gap in the peer (a genuine silence fault,
    # named by UdpDevice or by the core's own stall check); foreign frames taken for the
    # device's would instead make the real peer's frames stale ("... not advancing").
    for fault in rig.device_faults(t0):
        assert "not advancing" not in fault.detail and "backwards" not in fault.detail, fault
    # The preload is commanded again (waited for, not sampled: a genuine silence fault of a
    # starved host zeroes the last frame for a moment, then clears).
    wait_for(lambda: rig.nonzero_commands() > c0 + 200 and peer.last_force != Z3, 10, 0.005,
             "the preload commanded after the intrusion")  # fmt: skip
    extra = rig.status_extra()
    udp = extra.get("udp")  # UdpDevice.counters(), once the gateway status publishes them
    if udp is not None:
        assert udp["foreign_frames"] >= 300 + len(GARBAGE)
        assert udp["invalid_frames"] == 0
    # Shutdown: the gateway's last word to the motors is a zero frame.
    z0 = peer.zero_commands
    rig.proc.stop()
    wait_for(lambda: peer.zero_commands > z0, 5, what="a zero frame at shutdown")
    assert peer.last_force == Z3
