"""Demonstrations on disk: one .npz per trial, atomic, round trip exact."""

import json

import numpy as np
import pytest

from learner import Demonstration, load_demonstrations, save_demonstrations
from learner.synthetic import cake_demonstrations


def test_round_trip_is_exact(tmp_path):
    demos = cake_demonstrations(n_trials=3, n_samples=50, seed=1)
    matrix = Demonstration(demos[0].time_s, demos[0].position_m, demos[0].velocity_m_s,
                           demos[0].acceleration_m_s2, demos[0].force_n,
                           np.array([[300.0, 10.0], [5.0, 250.0]]), np.array([2.0, 3.0]),
                           trial_id="matrix gains/ü", meta={"note": "Γ full", "n": [1, 2]})
    demos.append(matrix)
    paths = save_demonstrations(tmp_path, demos)
    assert [p.name for p in paths][:1] == ["0000_cake-00.npz"] and len(paths) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)  # no temp files left
    loaded = load_demonstrations(tmp_path)
    assert [d.trial_id for d in loaded] == [d.trial_id for d in demos]
    for a, b in zip(demos, loaded):
        for name in ("time_s", "position_m", "velocity_m_s", "acceleration_m_s2", "force_n", "true_hand_position_m"):
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None and y is None) or np.array_equal(x, y)
        np.testing.assert_array_equal(a.joint_samples(), b.joint_samples())
        assert a.meta == b.meta
    np.testing.assert_array_equal(loaded[-1].stiffness_n_m, matrix.stiffness_n_m)
    assert isinstance(loaded[0].stiffness_n_m, float)


def test_errors(tmp_path):
    demos = cake_demonstrations(n_trials=2, n_samples=20, seed=1)
    with pytest.raises(ValueError, match="unique"):
        save_demonstrations(tmp_path, [demos[0], demos[0]])
    with pytest.raises(ValueError, match="does not exist"):
        load_demonstrations(tmp_path / "missing")
    with pytest.raises(ValueError, match="no demonstration files"):
        load_demonstrations(tmp_path)
    odd = Demonstration(demos[0].time_s, demos[0].position_m, demos[0].velocity_m_s,
                        demos[0].acceleration_m_s2, demos[0].force_n, trial_id="odd", meta={"x": object()})
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        save_demonstrations(tmp_path, [odd])
    (tmp_path / "0000_broken.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="0000_broken.npz: not a demonstration file"):
        load_demonstrations(tmp_path)


def test_future_format_version_rejected(tmp_path):
    demos = cake_demonstrations(n_trials=1, n_samples=20, seed=1)
    [path] = save_demonstrations(tmp_path, demos)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(str(arrays["header"]))
    arrays["header"] = np.array(json.dumps({**header, "format_version": 99}))
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="unsupported format version 99"):
        load_demonstrations(tmp_path)
