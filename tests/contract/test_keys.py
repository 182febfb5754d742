"""Key layout and id validation."""

from __future__ import annotations

import pytest

from wire import InvalidIdError, Keys, trial_id_from_key, validate_id


def test_device_keys():
    k = Keys(prefix="rehab", device_id="hd2-1")
    assert k.state == "rehab/device/hd2-1/state"
    assert k.command == "rehab/device/hd2-1/command"
    assert k.session == "rehab/device/hd2-1/session"
    assert k.status == "rehab/device/hd2-1/status"
    assert k.fault == "rehab/device/hd2-1/fault"
    assert k.control == "rehab/device/hd2-1/control"
    assert k.trial(12) == "rehab/device/hd2-1/trial/12"
    assert k.trials == "rehab/device/hd2-1/trial/*"
    assert k.assist_status == "rehab/assist/hd2-1/status"
    assert k.trial_summaries == "rehab/assist/hd2-1/status/performance"
    assert k.all_trial_summaries == Keys().all_trial_summaries == "rehab/assist/*/status/performance"
    assert k.all_devices("session") == "rehab/device/*/session"


def test_global_keys_and_custom_prefix():
    k = Keys(prefix="clinic1/rehab")
    assert k.model_current("door") == "clinic1/rehab/models/door/current"
    assert k.model_version("cake", "ab12") == "clinic1/rehab/models/cake/versions/ab12"
    assert k.model_versions("door") == "clinic1/rehab/models/door/versions/*"
    assert k.all_current_models == "clinic1/rehab/models/*/current"
    assert k.learner_control == "clinic1/rehab/learner/control"
    assert k.alive("gateway", "hd2-1") == "clinic1/rehab/alive/gateway/hd2-1"
    assert k.alive_any("assist") == "clinic1/rehab/alive/assist/*"
    assert k.alive_any() == "clinic1/rehab/alive/**"
    assert k.for_device("hd2-2").state == "clinic1/rehab/device/hd2-2/state"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a#b", "q?", "with space", 3, None,
                                 "x" * 129])  # fmt: skip
def test_bad_ids_rejected(bad):
    with pytest.raises(InvalidIdError):
        validate_id(bad)
    if bad is not None:  # None means "no device" for Keys
        with pytest.raises(InvalidIdError):
            Keys(device_id=bad)


@pytest.mark.parametrize("bad", ["", "rehab/", "/rehab", "re*hab", "a//b", "x$"])
def test_bad_prefix_rejected(bad):
    with pytest.raises(InvalidIdError):
        Keys(prefix=bad)


def test_device_keys_need_a_device():
    with pytest.raises(InvalidIdError):
        Keys().state  # noqa: B018
    with pytest.raises(InvalidIdError):
        Keys(device_id="d").trial(0)
    with pytest.raises(InvalidIdError):
        Keys().model_current("do/or")


def test_invalid_id_error_is_value_error():
    assert issubclass(InvalidIdError, ValueError)


def test_trial_id_from_key():
    assert trial_id_from_key("rehab/device/hd2-1/trial/12") == 12
    assert trial_id_from_key("rehab/device/hd2-1/trial/x") is None
    assert trial_id_from_key("rehab/device/hd2-1/state") is None
    assert trial_id_from_key("rehab/device/hd2-1/trial/0") is None
