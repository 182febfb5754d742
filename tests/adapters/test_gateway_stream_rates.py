"""``rehab gateway``'s stream rates: the trial rate and the slower idle rate reach the core; a rate
that does not divide the loop, or an idle message longer than a state batch holds, is refused by
name before anything starts."""

from __future__ import annotations

import argparse

import pytest

from gateway import main as gateway_main
from wire.errors import InvalidSettingsError


def _args(*flags: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    gateway_main.add_arguments(parser)
    return parser.parse_args(["--device", "sim", "--task", "door", "--insecure", *flags])


def test_the_default_streams_4_samples_a_message_in_trials_and_20_between_them():
    core = gateway_main.build_core_factory(_args(), [])(lambda payload: None, lambda message: None)
    assert (core.publish_every, core.idle_publish_every) == (4, 20)


def test_an_idle_rate_is_given_to_the_core():
    core = gateway_main.build_core_factory(_args("--idle-stream-rate-hz", "250"), [])(
        lambda payload: None, lambda message: None)
    assert core.idle_publish_every == 4


@pytest.mark.parametrize("rate, says", [("7", "must divide"), ("10", "at most 64"), ("0", "must be in")])
def test_an_idle_rate_the_stream_cannot_carry_is_refused_by_name(rate, says):
    with pytest.raises(InvalidSettingsError, match=f"--idle-stream-rate-hz.*{says}"):
        gateway_main.build_core_factory(_args("--idle-stream-rate-hz", rate), [])
