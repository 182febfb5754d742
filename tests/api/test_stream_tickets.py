"""Stream tickets through a real server: how the screen's EventSource opens a telemetry stream
without a token in its URL (single use, one device, the token's own validity and stream bound,
never written to the audit log)."""

from __future__ import annotations

import re
from urllib.parse import urlencode

import pytest

from tests.api.conftest import wait_for


def _ticket(api, token: str, device: str = "sim-1") -> dict:
    r = api.call("POST", f"/devices/{device}/telemetry/tickets", token)
    assert r.status_code == 201, r.text
    assert r.headers["cache-control"] == "no-store"
    return r.json()


def _stream(api, url: str, **params):
    query = urlencode({"max_events": 3, **params})
    return api.client.get(f"{url}{'&' if '?' in url else '?'}{query}")


@pytest.fixture
def live(live_factory):
    from clinic.fake_bus import FakeBus

    return live_factory(FakeBus(["sim-1", "sim-2"]), telemetry_streams_per_token=1)


def test_a_ticket_opens_one_stream_without_a_header_and_is_then_used_up(live):
    viewer = live.token("viewer")
    ticket = _ticket(live, viewer)
    assert ticket["url"] == f"/devices/sim-1/telemetry?ticket={ticket['ticket']}"
    assert ticket["expires_in_s"] == 30.0 and ticket["ticket"].startswith("rst_")
    r = _stream(live, ticket["url"])
    assert r.status_code == 200 and r.text.count("event: state") == 3
    again = _stream(live, ticket["url"])
    assert again.status_code == 401
    assert "already used" in again.json()["detail"]


def test_a_ticket_is_for_its_device_and_a_bearer_token_is_no_ticket(live):
    viewer = live.token("viewer")
    ticket = _ticket(live, viewer, "sim-1")
    r = _stream(live, "/devices/sim-2/telemetry", ticket=ticket["ticket"])
    assert r.status_code == 401 and "for device 'sim-1', not 'sim-2'" in r.json()["detail"]
    r = _stream(live, "/devices/sim-1/telemetry", ticket=viewer)
    assert r.status_code == 401 and "malformed stream ticket" in r.json()["detail"]
    r = _stream(live, "/devices/sim-1/telemetry")
    assert r.status_code == 401 and "missing bearer token" in r.json()["detail"]
    r = live.call("POST", "/devices/nope/telemetry/tickets", viewer)
    assert r.status_code == 404 and "never been seen" in r.json()["detail"]
    r = live.client.post("/devices/sim-1/telemetry/tickets")
    assert r.status_code == 401


def test_a_revoked_tokens_ticket_opens_nothing(live):
    viewer = live.token("viewer")
    ticket = _ticket(live, viewer)
    assert live.call("DELETE", f"/tokens/{viewer.split('_')[1]}").status_code == 200
    r = _stream(live, ticket["url"])
    assert r.status_code == 401 and "revoked" in r.json()["detail"]


def test_a_ticket_stream_counts_against_its_tokens_bound_and_frees_it_when_closed(live):
    viewer = live.token("viewer")
    token_id = viewer.split("_")[1]
    streams = live.app.state.clinic.streams
    ticket = _ticket(live, viewer)
    with live.client.stream("GET", ticket["url"]) as held:
        assert held.status_code == 200
        lines = held.iter_lines()
        assert any(line.startswith("event: state") for line in lines)
        refused = live.call("GET", "/devices/sim-1/telemetry", viewer, params={"max_events": 1})
        assert refused.status_code == 429  # the bound (1 here) is the token's, ticket or header
        lines.close()
    wait_for(lambda: streams.open_streams(token_id) == 0, 10.0, "the slot to be released")
    assert _stream(live, _ticket(live, viewer)["url"]).status_code == 200


def test_the_audit_names_the_ticket_by_its_id_never_the_ticket(live):
    viewer = live.token("viewer")
    ticket = _ticket(live, viewer)
    assert _stream(live, ticket["url"], rate_hz=10).status_code == 200
    rows = live.call("GET", "/audit", params={"limit": 1000}).json()
    opened = [e for e in rows if e["action"] == "telemetry"]
    issued = [e for e in rows if e["action"] == "telemetry_ticket"]
    assert len(opened) == 1 and len(issued) == 1
    assert opened[0]["token_id"] == viewer.split("_")[1] and opened[0]["role"] == "viewer"
    assert opened[0]["outcome"] == 200
    assert re.fullmatch(r"\?ticket=id-[0-9a-f]{12}&max_events=3&rate_hz=10",
                        opened[0]["detail"]), opened[0]["detail"]
    assert issued[0]["outcome"] == 201 and issued[0]["detail"] == "stream ticket for sim-1"
    secret = ticket["ticket"]
    assert not any(secret in str(e) or secret[4:] in str(e) for e in rows)
