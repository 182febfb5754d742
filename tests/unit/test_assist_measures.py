"""The per-trial continuity measures the gateway computes from its own 1 kHz record."""

import numpy as np
import pytest

from gateway.trials import COLUMNS, assist_measures

AX = COLUMNS.index("assist_force_n_x")
FLAGS = COLUMNS.index("flags")


def record(assist_x, flags=None):
    rows = np.zeros((len(assist_x), len(COLUMNS)))
    rows[:, AX] = assist_x
    if flags is not None:
        rows[:, FLAGS] = flags
    return rows


def test_a_smooth_assist_has_no_dropout():
    a = np.concatenate([np.linspace(0, 3, 500), np.full(500, 3.0), np.linspace(3, 0.5, 1000)])
    m = assist_measures(record(a))
    assert m == {"watchdog_trips": 0, "assist_dropouts": 0, "watchdog_dropouts": 0,
                 "max_assist_step_n": m["max_assist_step_n"],
                 "law_assist_variation_n_per_s": m["law_assist_variation_n_per_s"]}
    assert m["max_assist_step_n"] < 0.01


def test_a_watchdog_ramp_is_one_dropout_and_one_trip():
    a = np.full(300, 4.0)
    a[100:116] = np.linspace(4.0, 0.0, 16)  # the 16 ms trip ramp
    a[116:150] = 0.0
    flags = np.zeros(300)
    flags[100:150] = 1
    m = assist_measures(record(a, flags))
    assert m["assist_dropouts"] == 1 and m["watchdog_trips"] == 1 and m["watchdog_dropouts"] == 1
    assert abs(m["max_assist_step_n"] - 4.0) < 1e-9  # the return from 0 to 4 N in one sample


def test_small_forces_and_slow_falls_are_not_dropouts():
    slow = np.concatenate([np.full(100, 2.0), np.linspace(2.0, 0.0, 200)])  # 200 ms: a release
    tiny = np.concatenate([np.full(100, 0.8), np.zeros(50)])  # below the 1 N floor
    assert assist_measures(record(slow))["assist_dropouts"] == 0
    assert assist_measures(record(tiny))["assist_dropouts"] == 0


def test_three_separate_dropouts_are_counted_three_times():
    a = np.full(400, 2.0)
    for start in (50, 150, 300):
        a[start:start + 20] = 0.0
    m = assist_measures(record(a))
    assert m["assist_dropouts"] == 3 and m["watchdog_dropouts"] == 0  # no flag: the law's own


def test_empty_and_one_row_records():
    assert assist_measures(np.zeros((0, len(COLUMNS))))["assist_dropouts"] == 0
    assert assist_measures(np.zeros((1, len(COLUMNS))))["watchdog_trips"] == 0


def test_the_laws_variation_leaves_out_the_watchdogs_trip_and_its_re_engage_ramp():
    """A 3 N assist the law holds still, a trip (flag up 20 ms: down over 8 ms, at zero) and its
    re-engage over 20 ms: the record moves 6 N (down and back), the law nothing; a law that
    moves by itself outside the trip is counted in full."""
    a = np.full(1000, 3.0)
    a[400:408] = np.linspace(3.0, 0.0, 8)
    a[408:420] = 0.0
    a[420:440] = np.linspace(0.0, 3.0, 20)
    flags = np.zeros(1000)
    flags[400:420] = 1
    m = assist_measures(record(a, flags))
    assert m["law_assist_variation_n_per_s"] == pytest.approx(0.0)
    # without the flag the same record is the law's own: 6 N over 0.999 s
    assert assist_measures(record(a))["law_assist_variation_n_per_s"] == pytest.approx(6.0 / 0.999)
    wobble = a + 0.1 * (np.arange(1000) % 2)  # the law oscillating by 0.1 N every ms
    m = assist_measures(record(wobble, flags))
    assert m["law_assist_variation_n_per_s"] > 90.0  # ~0.1 N x 1000 steps/s, bar the trip's 40


def test_a_re_engage_longer_than_the_recovery_window_counts_its_remainder():
    a = np.full(400, 2.0)
    a[100:150] = 0.0
    a[150:200] = np.linspace(0.0, 2.0, 50)  # 50 ms back: 30 ms of it after the 20 ms window
    flags = np.zeros(400)
    flags[100:150] = 1
    m = assist_measures(record(a, flags))
    assert 0.0 < m["law_assist_variation_n_per_s"] * 0.399 < 2.0
