"""UdpDevice and FakeHD2Peer rules over real loopback sockets, on injected (fake) clocks.

Every frame is sent, then the receiver is polled until its counters move (bounded in count and
wall time), so no test depends on how fast loopback delivers; every timeout is on a fake clock.
"""

from __future__ import annotations

import socket
import time

import pytest

from gateway.errors import DeviceFault
from gateway.udp_bridge import (
    FakeHD2Peer, UdpDevice, pack_command, pack_state, unpack_command, unpack_state,
)  # fmt: skip

LOCAL = ("127.0.0.1", 0)
Z3 = (0.0, 0.0, 0.0)


class FakeClock:
    """A monotonic clock the test moves by hand (s)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(LOCAL)
    s.settimeout(2.0)
    return s


def state(seq: int, t: float, x: float = 0.0) -> bytes:
    return pack_state(seq, t, (x, 0.0, 0.0), Z3, Z3, Z3, Z3)


def deliver(sock: socket.socket, frame: bytes, dest, poll, snapshot) -> None:
    """Send ``frame`` and ``poll()`` the receiver until ``snapshot()`` changes (<= 2 s)."""
    before = snapshot()
    sock.sendto(frame, dest)
    deadline = time.monotonic() + 2.0
    for _ in range(20000):
        poll()
        if snapshot() != before:
            return
        if time.monotonic() > deadline:
            break
        time.sleep(0.0001)
    pytest.fail(f"frame to {dest} not taken within 2 s")


@pytest.fixture
def rig():
    clock = FakeClock()
    peer = udp_socket()
    device = UdpDevice(bind=LOCAL, peer=peer.getsockname(), clock=clock)

    def feed(frame: bytes, sender: socket.socket = peer) -> None:
        deliver(sender, frame, device.address, device.poll, device.counters)

    yield device, peer, feed, clock
    device.close()
    peer.close()


def test_a_peer_named_by_host_name_is_matched_by_address():
    peer = udp_socket()
    device = UdpDevice(bind=LOCAL, peer=("localhost", peer.getsockname()[1]))
    try:
        assert device.peer == peer.getsockname()
        deliver(peer, state(0, 0.0), device.address, device.poll, device.counters)
        assert device.foreign_frames == 0 and device.rebaselines == 1
    finally:
        device.close()
        peer.close()


def test_default_timeout_is_20_ms():
    assert UdpDevice.__init__.__defaults__[0] == 0.02


def test_a_single_frame_is_not_served_the_next_advancing_one_is(rig):
    device, _, feed, _ = rig
    feed(state(7, 1.0, x=0.01))
    with pytest.raises(DeviceFault, match="waiting for the next"):
        device.read()
    feed(state(8, 1.001, x=0.02))
    r = device.read()
    assert r.time_s == 1.001 and r.position_m[0] == 0.02
    assert device.samples == 1 and device.rebaselines == 1


def test_foreign_sender_is_dropped_and_counted(rig):
    device, _, feed, _ = rig
    feed(state(0, 0.0))
    feed(state(1, 0.001, x=0.01))
    intruder = udp_socket()
    try:
        feed(state(1000, 5.0, x=0.5), sender=intruder)
        feed(b"junk", sender=intruder)
    finally:
        intruder.close()
    assert device.foreign_frames == 2 and device.invalid_frames == 0
    r = device.read()
    assert r.position_m[0] == 0.01 and r.time_s == 0.001 and device.samples == 1


def test_frozen_clock_is_a_device_fault_after_the_timeout(rig):
    device, _, feed, clock = rig
    feed(state(0, 0.0))
    feed(state(1, 0.5))
    assert device.read().time_s == 0.5
    for _ in range(4):  # the same sample again and again, 5 ms apart: still within 20 ms
        clock.t += 0.005
        feed(state(1, 0.5))
        assert device.read().time_s == 0.5
    clock.t += 0.005
    feed(state(1, 0.5))
    with pytest.raises(DeviceFault, match=r"device clock frozen at t=0\.5"):
        device.read()
    assert device.stale_frames == 5 and device.timeouts == 1
    # A fault re-baselines on the next valid frame, but a frozen device never gets served again.
    for _ in range(5):
        clock.t += 0.005
        feed(state(1, 0.5))
        with pytest.raises(DeviceFault, match="frozen"):
            device.read()
    assert device.timeouts == 1 and device.rebaselines == 2


def test_time_frozen_while_seq_advances_is_a_fault(rig):
    device, _, feed, clock = rig
    feed(state(0, 0.0))
    feed(state(1, 0.5))
    for seq in range(2, 8):
        clock.t += 0.005
        feed(state(seq, 0.5))
    assert device.clock_frames == 6
    with pytest.raises(DeviceFault, match=r"frozen at t=0\.5.*seq advancing"):
        device.read()


def test_seq_going_backwards_is_rejected(rig):
    device, _, feed, _ = rig
    feed(state(9, 0.009))
    feed(state(10, 0.010, x=0.01))
    feed(state(5, 0.020, x=0.3))  # older seq, later time: still not a new sample
    assert device.stale_frames == 1
    r = device.read()
    assert r.time_s == 0.010 and r.position_m[0] == 0.01


def test_time_going_backwards_is_rejected_then_a_fault(rig):
    device, _, feed, clock = rig
    feed(state(0, 1.0))
    feed(state(1, 1.001))
    feed(state(2, 0.2, x=0.3))
    assert device.clock_frames == 1 and device.read().time_s == 1.001
    for seq in range(3, 8):  # sustained: seq advancing, time stuck behind
        clock.t += 0.005
        feed(state(seq, 0.2 + seq * 0.001, x=0.3))
    assert device.clock_frames == 6
    with pytest.raises(DeviceFault, match=r"went backwards: t=0\.207000 s after t=1\.001"):
        device.read()


def test_reboot_is_accepted_only_after_the_timeout_fault(rig):
    device, _, feed, clock = rig
    feed(state(500, 0.5))
    feed(state(501, 0.501))
    feed(state(0, 0.0))  # rebooted device: seq restarts
    feed(state(1, 0.001))
    assert device.stale_frames == 2 and device.read().time_s == 0.501
    clock.t += 0.021
    with pytest.raises(DeviceFault):
        device.read()
    feed(state(2, 0.002))  # re-baselines, not served
    with pytest.raises(DeviceFault):
        device.read()
    feed(state(3, 0.003, x=0.04))
    r = device.read()
    assert r.time_s == 0.003 and r.position_m[0] == 0.04


def test_silence_is_a_fault_that_names_it(rig):
    device, _, feed, clock = rig
    feed(state(0, 0.0))
    feed(state(1, 0.001))
    clock.t += 0.019
    device.read()
    clock.t += 0.002
    with pytest.raises(DeviceFault, match="no valid UDP state frame from 127.0.0.1"):
        device.read()


def test_garbage_from_the_peer_does_not_feed_the_device(rig):
    device, _, feed, clock = rig
    feed(state(0, 0.0))
    feed(state(1, 0.001))
    for frame in (b"junk", b"\x00" * 152, pack_command(3, (1.0, 0.0, 0.0))):
        clock.t += 0.008
        feed(frame)
    assert device.invalid_frames == 3
    with pytest.raises(DeviceFault, match=r"no valid UDP state frame.*3 invalid"):
        device.read()


def _command(sock: socket.socket) -> tuple:
    return unpack_command(sock.recvfrom(512)[0])


def test_zero_force_sends_a_zero_frame_at_once(rig):
    device, peer, _, _ = rig
    device.apply_force((3.0, -1.0, 0.5))
    device.step()
    seq, force, _ = _command(peer)
    assert force == (3.0, -1.0, 0.5)
    device.apply_force((3.0, -1.0, 0.5))  # stored, not sent: zero_force must not need a step
    device.zero_force()
    zseq, zforce, _ = _command(peer)
    assert zforce == Z3 and zseq > seq and device.zero_frames_sent == 1
    device.step()  # the stored force is zero from now on
    assert _command(peer)[1] == Z3


def test_close_sends_a_zero_frame_and_zero_force_never_raises(rig):
    device, peer, _, _ = rig
    device.apply_force((2.0, 0.0, 0.0))
    device.close()
    assert _command(peer)[1] == Z3
    device.zero_force()  # closed socket: swallowed, counted
    device.close()
    assert device.send_errors == 1


# -- the device side: FakeHD2Peer enforces the spec of the module doc ------------------------


@pytest.fixture
def hd2():
    clock = FakeClock()
    gw = udp_socket()
    peer = FakeHD2Peer(bind=LOCAL, gateway=gw.getsockname(), clock=clock, max_force_n=(10,) * 3)

    def snapshot():
        return (peer.commands, peer.invalid_commands, peer.foreign_commands,
                peer.stale_commands, peer.rebaselines)  # fmt: skip

    def send(frame: bytes, sender: socket.socket = gw) -> None:
        deliver(sender, frame, peer.address, peer.poll, snapshot)

    yield peer, send, clock
    peer.stop()
    gw.close()


def test_peer_takes_commands_only_from_the_gateway_and_clamps(hd2):
    peer, send, _ = hd2
    send(pack_command(1, (5.0, 0, 0)))  # re-baselines: not applied
    assert peer.applied_force == Z3 and peer.rebaselines == 1
    send(pack_command(2, (25.0, -30.0, 1.0)))
    assert peer.applied_force == (10.0, -10.0, 1.0) and peer.last_force == (25.0, -30.0, 1.0)
    assert peer.clamped_commands == 1
    intruder = udp_socket()
    try:
        send(pack_command(100, (0.0, 0.0, 9.0)), sender=intruder)
    finally:
        intruder.close()
    send(b"\x00" * 56)
    send(pack_command(2, Z3))  # seq not advancing
    assert (peer.foreign_commands, peer.invalid_commands, peer.stale_commands) == (1, 1, 1)
    assert peer.applied_force == (10.0, -10.0, 1.0)
    send(pack_command(3, Z3))
    assert peer.applied_force == Z3 and peer.zero_commands == 1


def test_peer_watchdog_zeroes_after_20_ms_and_then_rebaselines(hd2):
    peer, send, clock = hd2
    send(pack_command(1, (1.0, 0, 0)))
    send(pack_command(2, (2.0, 0, 0)))
    clock.t += 0.019
    assert peer.poll() == (2.0, 0.0, 0.0)
    clock.t += 0.001
    assert peer.poll() == Z3 and peer.watchdog_zeroings == 1
    send(pack_command(3, (3.0, 0, 0)))  # first after the trip: re-baselines only
    assert peer.applied_force == Z3 and peer.rebaselines == 2
    send(pack_command(4, (4.0, 0, 0)))
    assert peer.applied_force == (4.0, 0.0, 0.0)


def test_peer_frames_advance_and_its_fault_controls_act():
    gw = udp_socket()
    peer = FakeHD2Peer(bind=LOCAL, gateway=gw.getsockname()).start()
    try:
        def frames(n: int) -> list[tuple]:
            return [unpack_state(gw.recvfrom(512)[0]) for _ in range(n)]

        got = frames(20)
        assert all(b[2] == a[2] + 1 and b[3] > a[3] for a, b in zip(got, got[1:]))
        peer.freeze_clock = True
        prev = None
        for _ in range(1000):  # frames in flight, until the first repeat
            v = frames(1)[0]
            if v == prev:
                break
            prev = v
        frozen = frames(10)
        assert len({v[2:4] for v in frozen}) == 1
        peer.garbage = [b"junk"]
        deadline = time.monotonic() + 2.0
        for _ in range(1000):  # frames still in flight, then only garbage
            if gw.recvfrom(512)[0] == b"junk" or time.monotonic() > deadline:
                break
        assert gw.recvfrom(512)[0] == b"junk"
        peer.silent = True
        sent, ticks = peer.sent, peer.ticks
        deadline = time.monotonic() + 2.0
        while peer.ticks < ticks + 20 and time.monotonic() < deadline:
            time.sleep(0.001)
        assert peer.ticks >= ticks + 20 and peer.sent <= sent + 1
    finally:
        peer.stop()
        gw.close()
