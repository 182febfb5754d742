"""Stream tickets (pure): single use, one device, a short life, a bounded store."""

from __future__ import annotations

import itertools

import pytest

from clinic.stream_tickets import StreamTickets, TicketRefused


def _tickets(**kw) -> StreamTickets:
    counter = itertools.count()
    return StreamTickets(new_secret=lambda: f"{next(counter):043d}", **kw)


def test_a_ticket_opens_one_stream_of_its_device_for_its_token():
    tickets = _tickets()
    issued = tickets.issue("aaaaaaaaaaaa", "hd2-1", now_s=100.0)
    assert issued.ticket.startswith("rst_") and issued.expires_in_s == 30.0
    grant = tickets.redeem(issued.ticket, "hd2-1", now_s=101.0)
    assert (grant.token_id, grant.device_id) == ("aaaaaaaaaaaa", "hd2-1")
    assert len(grant.ticket_id) == 12 and grant.ticket_id not in issued.ticket
    with pytest.raises(TicketRefused, match="already used"):
        tickets.redeem(issued.ticket, "hd2-1", now_s=101.5)


def test_an_expired_ticket_is_refused():
    tickets = _tickets(lifetime_s=30.0)
    issued = tickets.issue("aaaaaaaaaaaa", "hd2-1", now_s=0.0)
    with pytest.raises(TicketRefused, match="expired"):
        tickets.redeem(issued.ticket, "hd2-1", now_s=30.0)
    assert tickets.outstanding() == 0


def test_a_ticket_for_another_device_is_refused_and_used_up():
    tickets = _tickets()
    issued = tickets.issue("aaaaaaaaaaaa", "hd2-1", now_s=0.0)
    with pytest.raises(TicketRefused, match="for device 'hd2-1', not 'hd2-2'"):
        tickets.redeem(issued.ticket, "hd2-2", now_s=1.0)
    with pytest.raises(TicketRefused):  # a refused try still spends it: no guessing the device
        tickets.redeem(issued.ticket, "hd2-1", now_s=1.0)


@pytest.mark.parametrize("bad", ["", "rhb_0123456789ab_" + "x" * 43, "rst_short", "rst_" + "!" * 43])
def test_malformed_tickets_and_bearer_tokens_are_refused(bad):
    with pytest.raises(TicketRefused, match="malformed"):
        _tickets().redeem(bad, "hd2-1", now_s=0.0)


def test_a_token_holds_a_bounded_number_of_unused_tickets_oldest_dropped():
    tickets = _tickets(per_token=3)
    issued = [tickets.issue("aaaaaaaaaaaa", "hd2-1", now_s=float(i)) for i in range(5)]
    other = tickets.issue("bbbbbbbbbbbb", "hd2-1", now_s=5.0)
    assert tickets.outstanding("aaaaaaaaaaaa") == 3 and tickets.outstanding() == 4
    for old in issued[:2]:
        with pytest.raises(TicketRefused):
            tickets.redeem(old.ticket, "hd2-1", now_s=6.0)
    for fresh in (*issued[2:], other):
        tickets.redeem(fresh.ticket, "hd2-1", now_s=6.0)
    assert tickets.outstanding() == 0


@pytest.mark.parametrize("kw, message", [({"lifetime_s": 0.5}, "lifetime_s"),
                                         ({"lifetime_s": 301.0}, "lifetime_s"),
                                         ({"per_token": 0}, "per_token")])
def test_settings_are_validated(kw, message):
    with pytest.raises(ValueError, match=message):
        StreamTickets(**kw)


def test_a_bad_secret_source_is_refused():
    with pytest.raises(ValueError, match="43 urlsafe"):
        StreamTickets(new_secret=lambda: "short").issue("aaaaaaaaaaaa", "hd2-1", now_s=0.0)


def test_the_core_loads_nothing_heavy():
    from tests.unit.test_pure_cores import HEAVY, loaded_by

    assert loaded_by("clinic.stream_tickets") & HEAVY == set()
