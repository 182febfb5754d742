"""`rehab simulate`: writes the set, fits the model, prints K and the fit quality."""

import argparse
import json

import pytest

from learner.demonstration_io import load_demonstrations
from simulator import cli


def _args(argv):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(argv)


def test_simulate_door_writes_set_model_and_summary(tmp_path, capsys):
    code = cli.run(_args(["--task", "door", "--trials", "2", "--out", str(tmp_path), "--seed", "1"]))
    assert code == 0
    out = capsys.readouterr().out
    assert "K = " in out and "held-out NLL" in out and "within ±2σ" in out
    demos = load_demonstrations(tmp_path / "door")
    assert len(demos) == 2 and demos[0].n_samples == 1600 and demos[0].q == 1
    summary = json.loads((tmp_path / "door_summary.json").read_text())
    assert summary["completed"] == 2 and summary["n_components"] >= 1
    assert summary["within_2sigma"][0] > 0.9
    assert summary["eq2_max_error_m"] < 0.5e-3
    assert (tmp_path / "door_model.bin").stat().st_size > 0


def test_simulate_needs_something_to_do(capsys):
    assert cli.run(_args([])) == 2
    assert "--out" in capsys.readouterr().err


@pytest.mark.parametrize("trials", ["1", "0"])
def test_simulate_refuses_too_few_trials(tmp_path, trials, capsys):
    assert cli.run(_args(["--trials", trials, "--out", str(tmp_path)])) == 2
