"""Golden values: the conditioning cores answer as they did before they shared one kernel.

tests/unit/gmr_golden.py holds mixtures, queries and every answer of ForcePredictor (single and
batch, with and without the support fallback), ConditionalGMM, marginal_force, TimeReference and
TimeTable as computed by commit cc2e844 (tests/unit/gmr_golden_make.py wrote it). The same
answers today must agree to 1e-12 (relative, or absolute below 1).
"""

import numpy as np
import pytest

from tests.unit.gmr_golden import CASES
from tests.unit.gmr_golden_make import _expected, _plain

TOLERANCE = 1e-12


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_answers_match_the_recorded_ones(case):
    mixture = {k: np.asarray(case[k]) for k in ("weights", "means", "covariances")}
    now = _expected({**case, **mixture, "time_range_s": tuple(case["time_range_s"])},
                    np.asarray(case["queries"]))
    for key, value in now.items():
        expected = case[key]
        if isinstance(expected, list) and expected and isinstance(expected[0], bool):
            assert _plain(value) == expected, key
            continue
        got, want = _leaves(_plain(value)), _leaves(expected)
        assert got.shape == want.shape, key
        np.testing.assert_allclose(got, want, rtol=TOLERANCE, atol=TOLERANCE, err_msg=key)


def _leaves(value) -> np.ndarray:
    """Every number of a nested list (e.g. of (mean, covariance) pairs), in order: (n,)."""
    if isinstance(value, list):
        parts = [_leaves(v) for v in value]
        return np.concatenate(parts) if parts else np.empty(0)
    return np.array([float(value)])
