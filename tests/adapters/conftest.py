"""Shared fixtures of the adapter tests: a zenoh session that connects nowhere, and what is
published on it under one key, decoded."""

from __future__ import annotations

import pytest

from wire.messages import decode
from wire.network import NetworkSettings


@pytest.fixture
def session():
    """A peer session with no endpoints: nothing leaves the process."""
    s = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()
    yield s
    s.close()


@pytest.fixture
def published(session):
    """``published(key, cls)``: a list that collects every message of type ``cls`` put on
    ``key`` in this session, decoded (undeclared at the test's end)."""
    subs = []

    def collect(key: str, cls) -> list:
        got: list = []
        subs.append(session.declare_subscriber(key, lambda s: got.append(decode(s.payload.to_bytes(), cls))))
        return got

    yield collect
    for sub in subs:
        sub.undeclare()
