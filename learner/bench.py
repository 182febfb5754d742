"""`rehab bench model`: GMR predict and fit timings beside the gmr package, printed as JSON.

Single-sample figures are per call (mean + covariance), measured with ``perf_counter_ns`` in
the same process and run as the baseline. Nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

__all__ = ["add_arguments", "run", "random_mixture"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``rehab bench model`` flags."""
    parser.add_argument("--calls", type=int, default=20000, help="single-sample calls to time (default 20000)")
    parser.add_argument("--baseline-calls", type=int, default=300, help="gmr package calls to time (default 300)")
    parser.add_argument("--batch", type=int, default=100_000, help="batch size (default 100000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-fit", action="store_true", help="skip the fit timings")
    parser.add_argument("--against", metavar="REV", default=None,
                        help="also time the single-sample queries of git revision REV beside today's, "
                             "in alternating blocks of the same run (ratios, not times, compare)")


def random_mixture(k: int, p: int, q: int, rng: np.random.Generator):
    """A well-conditioned random joint mixture: weights (K,), means (K, D), covariances (K, D, D)."""
    d = p + q + 1
    means = rng.normal(scale=2.0, size=(k, d))
    factors = rng.normal(size=(k, d, d))
    covariances = np.einsum("kij,klj->kil", factors, factors) * 0.3 + 0.5 * np.eye(d)
    return rng.dirichlet(np.ones(k) * 2.0), means, covariances


def _stats_us(samples_ns: list[int]) -> dict:
    arr = np.asarray(samples_ns, dtype=float) / 1e3
    return {"median_us": round(float(np.median(arr)), 2), "p99_us": round(float(np.percentile(arr, 99)), 2),
            "calls": int(arr.size)}


def _time_calls(fn, args_list, calls: int) -> list[int]:
    for a in args_list[:200]:
        fn(*a)
    out, clock, n = [], time.perf_counter_ns, len(args_list)
    for i in range(calls):
        a = args_list[i % n]
        start = clock()
        fn(*a)
        out.append(clock() - start)
    return out


def _single(args, rng) -> dict:
    from learner.impedance_model import ImpedanceModel

    k, p, q = 8, 2, 2
    weights, means, covs = random_mixture(k, p, q, rng)
    model = ImpedanceModel.from_mixture(weights, means, covs, p, time_range_s=(-10.0, 10.0))
    centres = means[rng.integers(k, size=500), p:] + 0.5 * rng.normal(size=(500, q + 1))
    queries = [(c[:q].copy(), float(c[q])) for c in centres]
    ours = _stats_us(_time_calls(model.predict_one, queries, args.calls))
    result = {"K": k, "p": p, "q": q, "predict_one": ours,
              "predict_single": _stats_us(_time_calls(model.predict, queries, args.calls)),
              "predict_detail_single": _stats_us(_time_calls(model.predict_detail, queries, args.calls))}
    try:
        from gmr import GMM
    except ImportError:
        result["gmr"] = None
        return result
    gmm = GMM(n_components=k, priors=weights, means=means, covariances=covs)
    idx = np.arange(p, p + q + 1)

    def baseline(h, t):
        cond = gmm.condition(idx, np.r_[h, t]).to_mvn()
        return cond.mean, cond.covariance

    theirs = _stats_us(_time_calls(baseline, queries, args.baseline_calls))
    result["gmr"] = {"call": "GMM.condition(in_idx, x).to_mvn()", **theirs}
    result["speedup_median"] = round(theirs["median_us"] / ours["median_us"], 1)
    worst = max(np.abs(model.predict_one(*a)[1] - baseline(*a)[1]).max() for a in queries[:50])
    result["max_abs_cov_diff_vs_gmr"] = float(worst)
    return result


def _against(args, rng) -> dict:
    """Today's predictor beside REV's on the single-sample benchmark's mixture and queries."""
    from learner.bench_revision import compare

    k, p, q = 8, 2, 2
    weights, means, covs = random_mixture(k, p, q, rng)
    centres = means[rng.integers(k, size=500), p:] + 0.5 * rng.normal(size=(500, q + 1))
    return compare(args.against, weights, means, covs, p, [(c[:q].copy(), float(c[q])) for c in centres])


def _batch(args, rng) -> dict:
    from learner.impedance_model import ImpedanceModel

    k, p, q = 8, 2, 2
    weights, means, covs = random_mixture(k, p, q, rng)
    model = ImpedanceModel.from_mixture(weights, means, covs, p, time_range_s=(-10.0, 10.0))
    x = means[rng.integers(k, size=args.batch), p:] + 0.5 * rng.normal(size=(args.batch, q + 1))
    h, t = x[:, :q].copy(), x[:, q].copy()
    model.predict(h[:1000], t[:1000])
    start = time.perf_counter()
    model.predict(h, t)
    elapsed = time.perf_counter() - start
    return {"queries": args.batch, "seconds": round(elapsed, 4), "queries_per_s": round(args.batch / elapsed)}


def _fit(name, demos) -> dict:
    from learner.impedance_model import ImpedanceModel

    start, cpu = time.perf_counter(), time.process_time()
    model = ImpedanceModel().fit(demos)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    selection = model.provenance_["selection"]
    return {"data": name, "trials": len(demos), "samples": sum(d.n_samples for d in demos),
            "p": model.p_, "q": model.q_, "k_selected": model.n_components_,
            "criterion": selection["criterion"], "k_tried": list(model.selection_scores_),
            "scores": [round(v, 3) for v in model.selection_scores_.values()],
            "seconds": round(elapsed, 3), "cpu_seconds": round(cpu, 3)}


def run(args: argparse.Namespace) -> int:
    """Run the benchmarks and print one JSON document."""
    import sklearn

    from learner.synthetic import cake_demonstrations, door_demonstrations

    rng = np.random.default_rng(args.seed)
    report = {
        "single_sample": _single(args, rng),
        "batch": _batch(args, rng),
        "environment": {"python": platform.python_version(), "numpy": np.__version__,
                        "sklearn": sklearn.__version__, "machine": platform.machine()},
    }
    if args.against:
        report["against_revision"] = _against(args, np.random.default_rng(args.seed))
    if not args.skip_fit:
        report["fit"] = [
            _fit("door-size (synthetic door, K by held-out demonstrations 1..10)",
                 door_demonstrations(5, 1600, seed=args.seed)),
            _fit("cake-size (synthetic cake, K by held-out demonstrations 1..10)",
                 cake_demonstrations(25, 600, seed=args.seed)),
        ]
    print(json.dumps(report, indent=2))
    return 0
