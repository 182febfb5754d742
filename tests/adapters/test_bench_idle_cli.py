"""``rehab bench idle`` refuses what it cannot measure, by name, before it starts anything."""

from __future__ import annotations

import argparse

import pytest

from rehab import bench_idle


@pytest.mark.parametrize("flags", [["--rates", "0"], ["--rates", "fast"], ["--seconds", "0"], ["--rounds", "11"]])
def test_a_run_it_cannot_measure_is_refused_by_name(flags, capsys):
    parser = argparse.ArgumentParser()
    bench_idle.add_arguments(parser)
    assert bench_idle.run(parser.parse_args(flags)) == 2
    assert "--rates" in capsys.readouterr().err
