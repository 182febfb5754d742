"""The per-trial continuity measures the gateway computes from its own 1 kHz record."""

import numpy as np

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
                 "max_assist_step_n": m["max_assist_step_n"]}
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
