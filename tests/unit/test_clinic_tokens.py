"""Pure token rules (lifetime, revocation, rotation grace) and the telemetry stream quota."""

from __future__ import annotations

import pytest

from clinic.security import (MAX_TOKEN_LIFETIME_S, active_tokens, expiry_after, format_instant,
                             parse_instant, token_refusal)
from clinic.telemetry import StreamQuota

NOW = "2025-03-01T08:00:00.000Z"


def _row(**kw):
    return {"token_id": "0123456789ab", "revoked_at": None, "replaced_by": None,
            "expires_at": "2025-03-01T20:00:00.000Z", **kw}


def test_expiry_is_the_lifetime_after_now_in_the_stored_form():
    assert expiry_after(NOW, 12 * 3600) == "2025-03-01T20:00:00.000Z"
    assert format_instant(parse_instant("2025-03-01T09:00:00+01:00")) == NOW


@pytest.mark.parametrize("lifetime_s", [0, 59.9, MAX_TOKEN_LIFETIME_S + 1, float("nan")])
def test_expiry_refuses_lifetimes_out_of_bounds(lifetime_s):
    with pytest.raises(ValueError, match="token lifetime"):
        expiry_after(NOW, lifetime_s)


def test_a_naive_instant_is_refused():
    with pytest.raises(ValueError, match="no time zone"):
        parse_instant("2025-03-01T08:00:00")


def test_valid_until_the_expiry_instant():
    assert token_refusal(_row(), NOW) is None
    assert token_refusal(_row(), "2025-03-01T19:59:59.999Z") is None
    why = token_refusal(_row(), "2025-03-01T20:00:00.000Z")
    assert why.startswith("token 0123456789ab expired at 2025-03-01T20:00:00.000Z")


def test_a_token_without_expiry_is_refused():
    assert "expired" in token_refusal(_row(expires_at=None), NOW)


def test_revoked_in_the_future_is_a_grace():
    row = _row(revoked_at="2025-03-01T08:01:00.000Z", replaced_by="ba9876543210")
    assert token_refusal(row, NOW) is None
    why = token_refusal(row, "2025-03-01T08:01:00.000Z")
    assert "revoked at 2025-03-01T08:01:00.000Z" in why and "successor is token ba9876543210" in why


def test_revocation_wins_over_expiry_in_the_message():
    row = _row(revoked_at=NOW, expires_at=NOW)
    assert "revoked" in token_refusal(row, NOW)


def test_active_tokens_filters_by_now():
    rows = [_row(token_id="a"), _row(token_id="b", revoked_at=NOW),
            _row(token_id="c", expires_at=NOW)]
    assert [r["token_id"] for r in active_tokens(rows, NOW)] == ["a"]


def test_stream_quota_bounds_each_token_and_frees_on_release():
    quota = StreamQuota(2)
    assert quota.acquire("t1") and quota.acquire("t1")
    assert not quota.acquire("t1")
    assert quota.acquire("t2")  # per token
    quota.release("t1")
    assert quota.open_streams("t1") == 1 and quota.acquire("t1")
    for _ in range(2):
        quota.release("t1")
    assert quota.open_streams("t1") == 0
    quota.release("t1")  # an extra release never makes room for more than the bound
    assert quota.acquire("t1") and quota.acquire("t1") and not quota.acquire("t1")


def test_stream_quota_needs_a_slot():
    with pytest.raises(ValueError, match="per_token must be at least 1; got 0"):
        StreamQuota(0)
