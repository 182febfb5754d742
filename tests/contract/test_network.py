"""NetworkSettings: flags, environment, validation, zenoh config."""

from __future__ import annotations

import argparse
import json

import pytest

from wire import InvalidSettingsError, NetworkSettings, add_network_arguments, qos


def parse(argv):
    parser = argparse.ArgumentParser()
    add_network_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_are_a_client_of_the_local_router():
    s = NetworkSettings.from_args(parse([]), env={})
    assert s.mode == "client" and s.connect == ("tcp/127.0.0.1:7447",) and s.listen == ()
    assert not s.multicast_scouting and s.prefix == "rehab"
    assert s.realtime_queue_size == 16 and s.lease_ms == 1000
    assert (s.connect_retry_init_ms, s.connect_retry_max_ms, s.connect_timeout_ms) == (100, 500, -1)


def test_router_default_listens_on_loopback():
    s = NetworkSettings.from_args(parse([]), env={}, default_mode="router")
    assert s.mode == "router" and s.listen == ("tcp/127.0.0.1:7447",) and s.connect == ()


def test_env_then_flags_take_precedence():
    env = {"REHAB_ZENOH_MODE": "peer", "REHAB_ZENOH_CONNECT": "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447",
           "REHAB_ZENOH_LISTEN": "tcp/127.0.0.1:7500", "REHAB_PREFIX": "clinic1/rehab",
           "REHAB_ZENOH_RT_QUEUE": "8", "REHAB_ZENOH_LEASE_MS": "2000",
           "REHAB_ZENOH_MULTICAST": "0"}  # fmt: skip
    s = NetworkSettings.from_args(parse([]), env=env)
    assert s.mode == "peer" and s.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447")
    assert s.listen == ("tcp/127.0.0.1:7500",) and s.prefix == "clinic1/rehab"
    assert s.realtime_queue_size == 8 and s.lease_ms == 2000
    s = NetworkSettings.from_args(
        parse(["--mode", "client", "--connect", "tcp/127.0.0.1:9000", "--prefix", "x",
               "--lease-ms", "500"]), env=env)  # fmt: skip
    assert s.mode == "client" and s.connect == ("tcp/127.0.0.1:9000",) and s.prefix == "x"
    assert s.lease_ms == 500


@pytest.mark.parametrize("kwargs", [
    {"mode": "server"},
    {"connect": ("127.0.0.1:7447",)},
    {"connect": ("tcp/127.0.0.1",)},
    {"connect": ("tcp/127.0.0.1:0",)},
    {"connect": ("tcp/127.0.0.1:70000",)},
    {"connect": ("carrier-pigeon/home:1",)},
    {"connect": ()},
    {"mode": "router", "listen": ()},
    {"prefix": "a*b"},
    {"realtime_queue_size": 0},
    {"lease_ms": 10},
    {"connect_retry_init_ms": 600, "connect_retry_max_ms": 500},
])  # fmt: skip
def test_bad_settings_refused(kwargs):
    with pytest.raises(InvalidSettingsError):
        NetworkSettings(**kwargs)


def test_bad_env_refused():
    with pytest.raises(InvalidSettingsError):
        NetworkSettings.from_env({"REHAB_ZENOH_LEASE_MS": "soon"})
    with pytest.raises(InvalidSettingsError):
        NetworkSettings.from_env({"REHAB_ZENOH_MULTICAST": "maybe"})


def test_listen_port_zero_allowed():
    NetworkSettings(mode="peer", listen=("tcp/127.0.0.1:0",))


def test_to_zenoh_config():
    s = NetworkSettings(mode="peer", connect=("tcp/127.0.0.1:7500",), listen=("tcp/127.0.0.1:7501",))
    cfg = s.to_zenoh_config()
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7500"]
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7501"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/queue/size/real_time")) == 16
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 1000
    retry = json.loads(cfg.get_json("connect/retry"))
    assert retry["period_init_ms"] == 100 and retry["period_max_ms"] == 500


def test_qos_per_stream():
    import zenoh

    assert qos.STATE.express and qos.STATE.priority == zenoh.Priority.REAL_TIME
    assert qos.COMMAND.congestion_control == zenoh.CongestionControl.DROP
    for name in ("session", "fault", "models", "status", "trial", "control"):
        q = qos.BY_STREAM[name]
        assert q.congestion_control == zenoh.CongestionControl.BLOCK and q.reliable
        assert q.priority != zenoh.Priority.REAL_TIME
    with pytest.raises(ValueError):
        qos.declare_publisher(None, "k", "nope")


class _FakeQuery:
    """What serve_control and answering use of a zenoh Query."""

    def __init__(self, payload: bytes | None) -> None:
        self.key_expr = "rehab/device/hd2-1/control"
        self.payload = None if payload is None else type("P", (), {"to_bytes": lambda _s: payload})()
        self.replies: list[bytes] = []
        self.dropped = 0

    def reply(self, key, payload, **kw) -> None:
        self.replies.append(payload)

    def drop(self) -> None:
        self.dropped += 1


def test_a_query_is_finished_when_its_handler_fails_not_when_the_gc_runs():
    """An error raised from another thread's answer (the gateway's loop) used to keep the Query
    alive in a reference cycle: the asker got its reply only at its own timeout (5 s)."""
    from wire.messages import ControlReply, decode
    from wire.rpc import answering, make_request, serve_control

    failure = ValueError("bad params")

    def handler(request, key):
        raise failure

    for payload in (make_request("start_trial", {"x": 1}), b"\xc1junk", None):
        query = _FakeQuery(payload)
        serve_control({"start_trial": handler})(query)
        assert query.dropped == 1 and len(query.replies) == 1
        assert decode(query.replies[0], ControlReply).ok is False

    query = _FakeQuery(b"")
    try:
        answering(lambda q: (_ for _ in ()).throw(RuntimeError("boom")))(query)
    except RuntimeError:
        pass
    assert query.dropped == 1


# -- the direct gateway<->assist link --------------------------------------------------------
def test_the_direct_link_needs_tls_and_gives_the_gateway_its_own_access_control(tmp_path):
    from wire.network import assist_link_settings, gateway_link_settings
    from wire.pki import throwaway_pki

    plain = NetworkSettings(insecure=True)
    with pytest.raises(InvalidSettingsError, match="needs TLS"):
        gateway_link_settings(plain, ("tcp/127.0.0.1:7448",), "hd2-1")
    with pytest.raises(InvalidSettingsError, match="needs TLS"):
        assist_link_settings(plain, ("tcp/127.0.0.1:7448",))
    pki = throwaway_pki(tmp_path, ["gateway-hd2-1", "assist-hd2-1"])
    gateway = NetworkSettings(connect=("tls/127.0.0.1:7447",), tls=pki.tls("gateway-hd2-1"))
    with pytest.raises(InvalidSettingsError, match="not tls/"):
        gateway_link_settings(gateway, ("tcp/127.0.0.1:7448",), "hd2-1")
    with pytest.raises(InvalidSettingsError, match="no endpoint"):
        gateway_link_settings(gateway, (), "hd2-1")
    linked, extra = gateway_link_settings(gateway, ("tls/127.0.0.1:7448",), "hd2-1")
    entries = linked.zenoh_entries()
    assert entries["mode"] == "peer" and entries["listen/endpoints"] == ["tls/127.0.0.1:7448"]
    assert entries["connect/endpoints"] == ["tls/127.0.0.1:7447"]  # still the router's client
    assert entries["transport/link/tls"]["enable_mtls"] and entries["transport/link/protocols"] == ["tls"]
    assert extra["access_control"]["default_permission"] == "deny"
    assert extra["scouting/gossip/enabled"] is False
    assist = NetworkSettings(connect=("tls/127.0.0.1:7447",), tls=pki.tls("assist-hd2-1"))
    link, link_extra = assist_link_settings(assist, ("tls/127.0.0.1:7448",))
    assert link.connect == ("tls/127.0.0.1:7448",) and link.listen == () and link.secure
    assert link_extra["connect/exit_on_failure"] is False
