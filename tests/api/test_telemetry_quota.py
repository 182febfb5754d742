"""The telemetry (SSE) streams a token may hold open are bounded, through a real uvicorn server:
the next stream is refused with 429, another token is not affected, and a stream the client
closes gives its slot back."""

from __future__ import annotations

import contextlib

import pytest

from tests.api.conftest import wait_for

LIMIT = 2
# How long the server may take to notice a client gone (its next event or disconnect poll):
# behaviour, not speed; failed once at 10 s with the box at load 10-20 (session 4).
NOTICE_S = 30.0


def _open(api, stack: contextlib.ExitStack, token: str):
    """Open a stream and read its first event (so it is really flowing); returns the response.
    It stays open until ``stack`` closes."""
    r = stack.enter_context(api.client.stream("GET", "/devices/sim-1/telemetry",
                                              headers=api.auth(token)))
    if r.status_code == 200:
        lines = r.iter_lines()
        assert any(line.startswith("event: state") for line in lines)
        # a line iterator dropped half-read closes the connection: keep it until the stack closes
        stack.callback(lines.close)
    return r


@pytest.fixture
def api(live_factory):
    return live_factory(telemetry_streams_per_token=LIMIT)


def test_the_stream_beyond_the_bound_is_429_and_a_closed_one_frees_its_slot(api):
    viewer = api.token("viewer")
    viewer_id = viewer.split("_")[1]
    streams = api.app.state.clinic.streams
    with contextlib.ExitStack() as held:
        first = contextlib.ExitStack()
        assert _open(api, first, viewer).status_code == 200
        for _ in range(LIMIT - 1):
            assert _open(api, held, viewer).status_code == 200
        with contextlib.ExitStack() as extra:
            refused = _open(api, extra, viewer)
            assert refused.status_code == 429
            refused.read()
            assert refused.json()["detail"] == (f"token {viewer_id} already has {LIMIT} telemetry "
                                                "streams open (the limit); close one before "
                                                "opening another")
        # a browser asks for a stream ticket first: refused there too, in the same words
        ticket = api.call("POST", "/devices/sim-1/telemetry/tickets", token=viewer)
        assert ticket.status_code == 429 and "telemetry streams open (the limit)" in ticket.json()["detail"]
        with contextlib.ExitStack() as other:  # the bound is per token
            assert _open(api, other, api.admin).status_code == 200
        first.close()  # the client goes away: the server notices and frees the slot
        wait_for(lambda: streams.open_streams(viewer_id) == LIMIT - 1, NOTICE_S,
                 "the closed stream's slot to be released")
        with contextlib.ExitStack() as again:
            assert _open(api, again, viewer).status_code == 200
    wait_for(lambda: streams.open_streams(viewer_id) == 0 and streams.open_streams(
        api.admin.split("_")[1]) == 0, NOTICE_S, "every slot to be released")
    audit = api.call("GET", "/audit", params={"limit": 1000}).json()
    outcomes = [e["outcome"] for e in audit if e["action"] == "telemetry"]
    assert sorted(outcomes) == [200] * (LIMIT + 2) + [429]


def test_a_finished_stream_frees_its_slot(api):
    viewer = api.token("viewer")
    streams = api.app.state.clinic.streams
    for _ in range(LIMIT + 1):  # more finished streams than the bound, one after another
        r = api.call("GET", "/devices/sim-1/telemetry", viewer, params={"max_events": 3})
        assert r.status_code == 200 and r.text.count("event: state") == 3
        # the client may see the end of the body just before the server has returned
        wait_for(lambda: streams.open_streams(viewer.split("_")[1]) == 0, NOTICE_S, "the slot back")


def test_the_bound_is_a_validated_setting():
    from clinic.config import Settings, SettingsError

    assert Settings(telemetry_streams_per_token=1).validated().telemetry_streams_per_token == 1
    for bad in (0, 65):
        with pytest.raises(SettingsError, match="telemetry_streams_per_token"):
            Settings(telemetry_streams_per_token=bad).validated()
