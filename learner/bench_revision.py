"""`rehab bench model --against REV`: today's GMR queries beside those of git revision REV, one run.

A refactoring of the 1 kHz path is judged by a ratio measured in the same process and load:
REV's ``learner/gmr.py``, ``learner/gmr_query.py`` and ``learner/time_reference.py`` are loaded
from git under private module names (their ``from learner.gmr import`` resolved to REV's gmr),
and both predictors answer the same queries in alternating blocks, so drift in the machine's
load falls on both. Nothing here asserts a time.
"""

from __future__ import annotations

import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

__all__ = ["load_revision", "compare"]

_MODULES = ("learner/gmr.py", "learner/gmr_query.py", "learner/time_reference.py")


def load_revision(rev: str) -> dict[str, types.ModuleType]:
    """REV's GMR modules by their path's stem (``gmr``, ``gmr_query``, ``time_reference``)."""
    root = Path(__file__).resolve().parents[1]
    loaded: dict[str, types.ModuleType] = {}
    saved = sys.modules.get("learner.gmr")
    try:
        for path in _MODULES:
            try:
                source = subprocess.run(["git", "-C", str(root), "show", f"{rev}:{path}"], check=True,
                                        capture_output=True, text=True).stdout
            except (OSError, subprocess.CalledProcessError) as exc:
                detail = getattr(exc, "stderr", "") or exc
                raise ValueError(f"cannot read {path} at revision {rev!r} from {root}: {detail}") from None
            name = f"_rev_{Path(path).stem}"
            module = types.ModuleType(name)
            sys.modules[name] = module  # dataclasses look their module up while decorating
            exec(compile(source, f"{rev}:{path}", "exec"), module.__dict__)
            loaded[Path(path).stem] = module
            if path == "learner/gmr.py":
                sys.modules["learner.gmr"] = module  # REV's gmr_query must see REV's gmr
    finally:
        if saved is None:
            sys.modules.pop("learner.gmr", None)
        else:
            sys.modules["learner.gmr"] = saved
    return loaded


def _block_ns(fn, queries, calls: int) -> float:
    """Median ns per call over ``calls`` calls cycling through ``queries``."""
    clock, n, out = time.perf_counter_ns, len(queries), []
    for i in range(calls):
        args = queries[i % n]
        start = clock()
        fn(*args)
        out.append(clock() - start)
    return float(np.median(out))


def _alternating(ours, theirs, queries, rounds: int, calls: int) -> dict:
    """Blocks of ``calls`` calls, ours and REV's in turns (order swapped each round)."""
    for fn in (ours, theirs):
        _block_ns(fn, queries, 200)
    ratios, ours_ns, theirs_ns = [], [], []
    for r in range(rounds):
        pair = [(ours, ours_ns), (theirs, theirs_ns)]
        for fn, sink in (pair if r % 2 == 0 else pair[::-1]):
            sink.append(_block_ns(fn, queries, calls))
        ratios.append(ours_ns[-1] / theirs_ns[-1])
    return {"ours_median_us": round(float(np.median(ours_ns)) / 1e3, 3),
            "rev_median_us": round(float(np.median(theirs_ns)) / 1e3, 3),
            "ratio_ours_over_rev": round(float(np.median(ratios)), 3),
            "ratio_range": [round(min(ratios), 3), round(max(ratios), 3)], "rounds": rounds,
            "calls_per_block": calls}


def compare(rev: str, weights, means, covariances, p: int, queries, rounds: int = 20,
            calls: int = 2000) -> dict:
    """ForcePredictor.predict_one and TimeReference.predict_one, ours over REV's, same queries.

    ``queries`` is a list of (h (q,), t) pairs. Also the largest difference of the answers.
    """
    from learner.gmr_query import ForcePredictor
    from learner.time_reference import TimeReference

    old = load_revision(rev)
    time_range = (float(means[:, -1].min()), float(means[:, -1].max()))
    ours = ForcePredictor(weights, means, covariances, p, time_range_s=time_range)
    theirs = old["gmr_query"].ForcePredictor(weights, means, covariances, p, time_range_s=time_range)
    ref_ours = TimeReference(weights, means, covariances, p, time_range)
    ref_theirs = old["time_reference"].TimeReference(weights, means, covariances, p, time_range)
    times = [(t,) for _, t in queries]
    diff = max(max(float(np.max(np.abs(a - b))) for a, b in zip(ours.predict_one(*q), theirs.predict_one(*q)))
               for q in queries)
    diff_t = max(max(float(np.max(np.abs(a - b))) for a, b in zip(ref_ours.predict_one(*t),
                                                                   ref_theirs.predict_one(*t)))
                 for t in times)
    return {"revision": rev,
            "force_predictor_predict_one": _alternating(ours.predict_one, theirs.predict_one, queries,
                                                        rounds, calls),
            "time_reference_predict_one": _alternating(ref_ours.predict_one, ref_theirs.predict_one, times,
                                                       rounds, max(calls // 4, 1)),
            "time_table_build": _table_builds(ref_ours, ref_theirs, old["time_reference"].TimeTable),
            "max_abs_diff_force_predictor": diff, "max_abs_diff_time_reference": diff_t}


def _table_builds(ref_ours, ref_theirs, their_table, rounds: int = 6) -> dict:
    """Seconds to tabulate E[r | t] at 1 ms (what the assist does when a model arrives), in turns."""
    from learner.time_reference import TimeTable

    ours_s, theirs_s = [], []
    for r in range(rounds):
        pair = [(lambda: TimeTable(ref_ours), ours_s), (lambda: their_table(ref_theirs), theirs_s)]
        for build, sink in (pair if r % 2 == 0 else pair[::-1]):
            start = time.perf_counter()
            build()
            sink.append(time.perf_counter() - start)
    return {"ours_median_s": round(float(np.median(ours_s)), 4), "rev_median_s": round(float(np.median(theirs_s)), 4),
            "ratio_ours_over_rev": round(float(np.median(ours_s)) / float(np.median(theirs_s)), 3),
            "rows": len(TimeTable(ref_ours).mean), "rounds": rounds}


def _calls_main(argv=None) -> int:
    """``python -m learner.bench_revision OP N [--rev REV]``: only N calls of OP, for callgrind.

    Instruction counts are repeatable under load: run it with N and with 0 under
    ``valgrind --tool=callgrind`` and divide the difference by N. OP is ``force_one`` (the
    assist's per-sample query), ``time_one``, ``time_chunk`` (one TimeTable chunk) or ``table``.
    """
    import argparse

    from learner.bench import random_mixture

    parser = argparse.ArgumentParser(prog="python -m learner.bench_revision")
    parser.add_argument("op", choices=("force_one", "time_one", "time_chunk", "table"))
    parser.add_argument("calls", type=int)
    parser.add_argument("--rev", default=None, help="REV's code instead of today's")
    args = parser.parse_args(argv)
    if args.rev:
        old = load_revision(args.rev)
        predictor, reference, table = (old["gmr_query"].ForcePredictor, old["time_reference"].TimeReference,
                                       old["time_reference"].TimeTable)
    else:
        from learner.gmr_query import ForcePredictor as predictor
        from learner.time_reference import TimeReference as reference
        from learner.time_reference import TimeTable as table
    weights, means, covs = random_mixture(8, 2, 2, np.random.default_rng(0))
    time_range = (float(means[:, -1].min()), float(means[:, -1].max()))
    force, by_time = predictor(weights, means, covs, 2, time_range_s=time_range), reference(weights, means, covs, 2)
    h, chunk = np.array([0.1, -0.2]), np.linspace(*time_range, table.CHUNK_ROWS)
    run = {"force_one": lambda: force.predict_one(h, 0.3), "time_one": lambda: by_time.predict_one(0.3),
           "time_chunk": lambda: by_time.predict_batch(chunk), "table": lambda: table(by_time)}[args.op]
    run()  # first-call costs (lazy imports, caches) fall outside the difference
    for _ in range(args.calls):
        run()
    return 0


if __name__ == "__main__":
    raise SystemExit(_calls_main())
