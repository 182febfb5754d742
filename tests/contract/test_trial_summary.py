"""The assist's per-trial summary is its own message; the older ServiceStatus shape is mapped."""

from __future__ import annotations

import pytest

from assist.performance import TrialPerformance
from tests.contract.test_messages import SAMPLES
from wire import DecodeCounters, DecodeError, ServiceStatus, TrialSummary, decode, encode

SUMMARY = next(m for m in SAMPLES if type(m) is TrialSummary)


def _legacy(**counters) -> ServiceStatus:
    """The summary as an assist before TrialSummary sent it: the trial's number in ``seq``."""
    body = {**SUMMARY.measures(), **counters}
    return ServiceStatus(seq=body["trial_id"], stamp_ns=7, service="assist", instance="assist-hd2-1",
                         counters=body)


def test_the_measures_are_the_ones_the_assist_computes():
    """A measure added to TrialPerformance needs a field here (and the other way round)."""
    identity = set(TrialSummary.IDENTITY) | {"instance"}
    assert set(TrialSummary.SCHEMA) - identity == set(TrialPerformance().summary())


def test_measures_without_a_model_travel_as_none():
    none = TrialSummary(**{**SUMMARY.__dict__, "force_rmse_n": None, "in_band_fraction": None})
    assert decode(encode(none), TrialSummary) == none


@pytest.mark.parametrize("field,value,reason", [
    ("controller", "pid", "invalid_value"), ("patient_share", "high", "wrong_type"),
    ("mean_assist_n", None, "wrong_type"), ("trial_id", -1, "invalid_value"),
])  # fmt: skip
def test_bad_fields_are_refused_with_their_reason(field, value, reason):
    bad = TrialSummary(**{**SUMMARY.__dict__, field: value})
    with pytest.raises(DecodeError) as info:
        decode(encode(bad), TrialSummary)
    assert info.value.reason == reason and field in str(info.value)


def test_an_older_assists_service_status_is_mapped_field_by_field():
    mapped = decode(encode(_legacy()), TrialSummary)
    assert mapped.measures() == SUMMARY.measures()
    assert (mapped.seq, mapped.stamp_ns, mapped.instance) == (0, 7, "assist-hd2-1")


@pytest.mark.parametrize("legacy,words", [
    (_legacy(patient_share="most"), "patient_share"),
    (ServiceStatus(seq=1, stamp_ns=2, service="assist", instance="a", counters={"cycles": 10}),
     "missing fields"),
    (ServiceStatus(seq=1, stamp_ns=2, service="learner", instance="l", counters=SUMMARY.measures()),
     "service 'learner'"),
])  # fmt: skip
def test_an_old_shape_that_is_not_a_whole_summary_is_refused_clearly(legacy, words):
    counters = DecodeCounters()
    assert counters.try_decode(encode(legacy), TrialSummary) is None
    assert words in counters.last_error


def test_other_map_kinds_are_refused_as_the_wrong_kind():
    for other in SAMPLES:
        if type(other) not in (TrialSummary, ServiceStatus) and hasattr(other, "SCHEMA"):
            with pytest.raises(DecodeError) as info:
                decode(encode(other), TrialSummary)
            assert info.value.reason == "wrong_kind" and "'trial_summary'" in str(info.value)
