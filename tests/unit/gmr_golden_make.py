"""Writes tests/unit/gmr_golden.py: the conditioning cores' outputs at fixed mixtures and queries.

Run once against the code whose answers are to be kept (it was commit cc2e844, before the four
conditioning routines became one kernel)::

    .venv/bin/python -m tests.unit.gmr_golden_make > tests/unit/gmr_golden.py

The mixtures themselves are written into the file too (a random generator's stream, or a fit's
EM, may change with a library's version; the stored numbers do not). Queries cover every branch
of the predictor: inside the support, the blend towards the marginal, the marginal alone, t
clamped to the trained range, and the far limit where no polynomial is evaluated.
"""

from __future__ import annotations

import numpy as np

from learner.bench import random_mixture
from learner.gmr import ConditionalGMM, marginal_force
from learner.gmr_query import ForcePredictor
from learner.time_reference import TimeReference, TimeTable

#: Distances (in the chosen component's input standard deviations) the queries are placed at.
DISTANCES = (0.0, 1.5, 4.3, 5.6, 12.0, 3e7)


def _mixtures() -> list[dict]:
    from learner.impedance_model import ImpedanceModel
    from learner.synthetic import cake_demonstrations, door_demonstrations

    out = []
    for name, k, p, q, seed, force_offset in (("p1q1", 3, 1, 1, 11, 25.0), ("p2q2", 4, 2, 2, 22, -8.0),
                                              ("p2q1", 5, 2, 1, 21, 0.0)):
        w, mu, cov = random_mixture(k, p, q, np.random.default_rng(seed))
        mu[:, :p] += force_offset
        out.append({"name": name, "p": p, "weights": w, "means": mu, "covariances": cov,
                    "time_range_s": (float(mu[:, -1].min()), float(mu[:, -1].max()))})
    for name, demos in (("door", door_demonstrations(seed=0)), ("cake", cake_demonstrations(6, 300, seed=0))):
        model = ImpedanceModel(n_components=4, random_state=0).fit(demos)
        out.append({"name": name, "p": model.p_, "weights": model.weights_, "means": model.means_,
                    "covariances": model.covariances_, "time_range_s": model.time_range_s_})
    return out


def _queries(case: dict, rng: np.random.Generator) -> np.ndarray:
    """Inputs [h; t] (n, m): around each component at every distance, plus times out of range."""
    p, mu, cov = case["p"], case["means"], case["covariances"]
    rows = []
    for i in range(len(mu)):
        chol = np.linalg.cholesky(cov[i, p:, p:])
        for d in DISTANCES:
            u = rng.normal(size=chol.shape[0])
            rows.append(mu[i, p:] + chol @ (d * u / np.linalg.norm(u)))
    lo, hi = case["time_range_s"]
    for t in (lo - 3.0, hi + 0.5, hi + 1e4):
        rows.append(np.r_[mu[0, p:-1], t])
    return np.array(rows)


def _expected(case: dict, x: np.ndarray) -> dict:
    w, mu, cov, p, tr = case["weights"], case["means"], case["covariances"], case["p"], case["time_range_s"]
    q = x.shape[1] - 1
    default = ForcePredictor(w, mu, cov, p, time_range_s=tr)
    plain = ForcePredictor(w, mu, cov, p, support_levels=None, covariance="weighted_squares_approximation")
    one = [default.predict_detail(xi[:q], float(xi[q])) for xi in x]
    batch = default.predict_batch(x[:, :q], x[:, q])
    plain_one = [plain.predict_one(xi[:q], float(xi[q])) for xi in x]
    cg = ConditionalGMM.from_joint(w, mu, cov, p)
    inside = x[: len(w) * len(DISTANCES)].reshape(len(w), len(DISTANCES), -1)[:, :3].reshape(-1, q + 1)
    reference = TimeReference(w, mu, cov, p, time_range_s=tr)
    times = np.r_[np.linspace(tr[0] - 1.0, tr[1] + 1.0, 9), x[-3:, -1]]
    table = TimeTable(reference, step_s=(tr[1] - tr[0]) / 50.0)
    return {
        "one_mean": [o.mean for o in one], "one_cov": [o.covariance for o in one],
        "one_support": [o.support for o in one], "one_mahalanobis": [o.mahalanobis for o in one],
        "one_extrapolated": [bool(o.extrapolated) for o in one],
        "batch_mean": batch.mean, "batch_cov": batch.covariance, "batch_support": batch.support,
        "batch_mahalanobis": batch.mahalanobis, "batch_extrapolated": batch.extrapolated,
        "plain_one_mean": [m for m, _ in plain_one], "plain_one_cov": [c for _, c in plain_one],
        "plain_batch_cov": plain.predict_batch(x[:, :q], x[:, q]).covariance,
        "inside": inside, "conditional_total": cg.moments(inside), 
        "conditional_squares": cg.moments(inside, "weighted_squares_approximation"),
        "marginal": marginal_force(w, mu, cov, p),
        "times": times, "time_one": [reference.predict_one(float(t)) for t in times],
        "time_batch": reference.predict_batch(times), "table": [table.lookup(float(t)) for t in times],
    }


def _plain(value):
    """Nested lists of Python floats/bools: exact through repr."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, np.bool_)):
        return value.item()
    return value


def main() -> None:
    rng = np.random.default_rng(2026)
    print('"""Generated by tests/unit/gmr_golden_make.py (see there); do not edit by hand."""')
    print()
    print("from math import inf, nan  # noqa: F401  (repr of non-finite floats)")
    print()
    print("CASES = [")
    for case in _mixtures():
        x = _queries(case, rng)
        record = {**{k: case[k] for k in ("name", "p", "weights", "means", "covariances", "time_range_s")},
                  "queries": x, **_expected(case, x)}
        print("    {")
        for key, value in record.items():
            print(f"        {key!r}: {_plain(value)!r},")
        print("    },")
    print("]")


if __name__ == "__main__":
    main()
