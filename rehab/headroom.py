"""How much of the work could a cake patient be left, at most, and still cut the cake? (issue 14)

    python -m rehab.headroom [--full] [--person patient-2] [--seeds N] [--wall-mm 7 10] [--evals 400] [--law NAME]

The issue asks every patient's share under the band law to exceed the fixed-gain PID's by 0.05.
Whether a law *can* do that for a given patient is a question about the patient and the task,
not the law: this searches, on the quick (or full) demo's cake model and seeds, over assistance
patterns that know what no law knows — the cake's arc and the trial's outcome
(:class:`rehab.headroom_pattern.ArcPattern`: the fixed law's command rewritten in the arc's
frame, help along the arc scaled in time, none across it but a wall at ``--wall-mm`` from the
arc, the vertical help scaled in time) — for the largest patient share (the report's,
``rehab.report``) of a trial that completes. Each wall is a completion margin: the cake fails a
knife more than 12 mm off the arc, and the live loop's watchdog trips cost some of it
(docs/METHOD.md). The search is Powell's method (bounded, from half the fixed law's help along
the arc; from all of it if evaluations remain), ``--evals`` trials in all; what it finds is a
lower bound on the family's best, and the family's best bounds nothing outside the family: it
says how much room there is for this patient, not that no pattern could find more.

Same plans and seeds as ``rehab.law_study`` (``--seeds N``: the demo's seed and the N − 1
after it); one trial is the law study's direct path (4-sample batches one stream period late,
ending on success). The fixed law's share on the same seed is the baseline, as in the report.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from scipy.optimize import minimize

from assist.adaptive_pid import AdaptivePidSettings
from rehab.headroom_pattern import ArcPattern
from rehab.law_study import _PATIENT_TRIAL, FULL, LAWS, QUICK, _entry, fit_model, run_trial
from wire.tasks import DEFAULT_CONTROLLER, FIXED_GAIN_CONTROLLER

#: Where the pattern's scales are set: along the arc every 0.25 s of the cut (the arc starts at
#: ~2 s), vertically every 1 s of the trial.
TANGENTIAL_KNOTS_S = tuple(float(t) for t in np.arange(2.0, 6.001, 0.25))
VERTICAL_KNOTS_S = tuple(float(t) for t in np.arange(0.0, 6.001, 1.0))
WALL_STIFFNESS_N_M = 3000.0
SCALE_MAX = 2.0
FIXED = replace(AdaptivePidSettings(), adaptive=False)


def pattern(task, x, wall_m: float) -> ArcPattern:
    """The pattern of the search's vector ``x`` (tangential scales, then vertical)."""
    n = len(TANGENTIAL_KNOTS_S)
    return ArcPattern(task.arc_center_m, task.arc_radius_m, TANGENTIAL_KNOTS_S, tuple(map(float, x[:n])),
                      VERTICAL_KNOTS_S, tuple(map(float, x[n:])), wall_m, WALL_STIFFNESS_N_M)  # fmt: skip


def trial(task, prepared, profile, person: str, seed: int, reshape=None, settings: AdaptivePidSettings = FIXED) -> dict:
    """One cake trial under the fixed law (or ``settings``), its commands rewritten by
    ``reshape`` (None: as they are): the report's trial entry (share, completion, path error)."""
    rec, perf, _ = run_trial(task, prepared, person, seed, True, settings, reshape=reshape)
    controller = DEFAULT_CONTROLLER if settings.adaptive else FIXED_GAIN_CONTROLLER
    return _entry(rec, perf, profile, person, True, controller, None)


def along_the_arc(task, wall_m: float) -> ArcPattern:
    """A law's own command kept along the arc only, the wall across it: what a law would leave
    the patient if a channel on the true arc took the help across it off its hands."""
    return ArcPattern(task.arc_center_m, task.arc_radius_m, (0.0,), (1.0,), (0.0,), (1.0,), wall_m, WALL_STIFFNESS_N_M)


def objective(entry: dict, fixed_share: float) -> float:
    """What the search minimises: minus the share gain of a completed trial; a trial that did
    not complete scores worse than any that did (1 plus what it lacked of the task's score),
    so the search is led back toward completing."""
    gain = entry["patient_share"] - fixed_share
    return -gain if entry["completed"] else 1.0 + (1.0 - entry["score"]) - gain


def search(task, prepared, profile, person: str, seed: int, wall_m: float, evals: int,
           law: AdaptivePidSettings | None = None) -> dict:  # fmt: skip
    """The largest share gain found over the fixed law on ``seed`` with the wall at ``wall_m``;
    with ``law``, also that law's gain kept along the arc with the same wall (``law_along_gain``)."""
    fixed = trial(task, prepared, profile, person, seed)
    along = None
    if law is not None:
        e = trial(task, prepared, profile, person, seed, along_the_arc(task, wall_m), law)
        along = {"law_along_gain": e["patient_share"] - fixed["patient_share"] if e["completed"] else None,
                 "law_along_path_error_m": e["path_error_m"]}  # fmt: skip
    best: dict = {"gain": None}
    tried = [0, 0]

    def f(x):
        e = trial(task, prepared, profile, person, seed, pattern(task, x, wall_m))
        tried[0] += 1
        tried[1] += bool(e["completed"])
        gain = e["patient_share"] - fixed["patient_share"]
        if e["completed"] and (best["gain"] is None or gain > best["gain"]):
            best.update(gain=gain, share=e["patient_share"], completion_s=e["completion_time_s"],
                        path_error_m=e["path_error_m"], mean_assist_n=e["mean_assist_n"],
                        tangential_scale=[round(float(v), 2) for v in x[:len(TANGENTIAL_KNOTS_S)]],
                        vertical_scale=[round(float(v), 2) for v in x[len(TANGENTIAL_KNOTS_S):]])  # fmt: skip
        return objective(e, fixed["patient_share"])

    n_t, n_z = len(TANGENTIAL_KNOTS_S), len(VERTICAL_KNOTS_S)
    bounds = [(0.0, SCALE_MAX)] * (n_t + n_z)
    # Two starts: half the fixed law's help along the arc, then all of it (scales 1).
    for start in (np.concatenate([np.full(n_t, 0.5), np.ones(n_z)]), np.ones(n_t + n_z)):
        if tried[0] >= evals:
            break
        minimize(f, start, method="Powell", bounds=bounds,
                 options={"maxfev": max(evals - tried[0], 1), "xtol": 0.02, "ftol": 1e-5})  # fmt: skip
    return {"person": person, "seed": seed, "wall_m": wall_m, "fixed_share": fixed["patient_share"],
            "fixed_completed": fixed["completed"], "fixed_path_error_m": fixed["path_error_m"],
            "evaluations": tried[0], "completed_evaluations": tried[1], **best, **(along or {})}  # fmt: skip


def headroom(full: bool, person: str, n_seeds: int, walls_m: list[float], evals: int, each=None,
             law: AdaptivePidSettings | None = None) -> dict:  # fmt: skip
    """``search`` over the plan's seeds for ``person`` and each wall (``each(plan, K, i, row)``
    called as row i is found: a search takes minutes)."""
    plan = (FULL if full else QUICK)["cake"]
    task, prepared, model, profile, _ = fit_model("cake", plan)
    name = "full" if full else "quick"
    first = plan[0] * 1000 + 500 + _PATIENT_TRIAL[person]
    rows = []
    for seed in range(first, first + n_seeds):
        for wall in walls_m:
            rows.append(search(task, prepared, profile, person, seed, wall, evals, law))
            if each is not None:
                each(name, int(model.n_components_), len(rows) - 1, rows[-1])
    return {"plan": name, "components": int(model.n_components_), "rows": rows}


def _print_header(plan: str, components: int) -> None:
    print(f"\n== cake ({plan} plan, K={components}): the largest share gain over the fixed law found "
          f"with the knife held within the wall (tolerance 12 mm)", flush=True)  # fmt: skip


def _print_row(r: dict) -> None:
    head = (f"  {r['person']} seed {r['seed']} wall {r['wall_m'] * 1e3:4.1f} mm: fixed share "
            f"{r['fixed_share']:.3f} (path {r['fixed_path_error_m'] * 1e3:.1f} mm)")  # fmt: skip
    if r["gain"] is None:
        print(f"{head}; no pattern completed ({r['evaluations']} tried)", flush=True)
        return
    print(f"{head}; best {r['share']:.3f} = {r['gain']:+.3f}, completes at {r['completion_s']:.2f} s, "
          f"path {r['path_error_m'] * 1e3:.1f} mm ({r['completed_evaluations']}/{r['evaluations']} completed)")
    print(f"    along the arc from 2 s every 0.25 s: {r['tangential_scale']}")
    print(f"    vertical from 0 s every 1 s:        {r['vertical_scale']}", flush=True)
    if "law_along_gain" in r:
        gain = "did not complete" if r["law_along_gain"] is None else f"{r['law_along_gain']:+.3f}"
        print(f"    the law's command along the arc only, same wall: {gain} "
              f"(path {r['law_along_path_error_m'] * 1e3:.1f} mm)", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rehab.headroom", description=__doc__.split("\n\n")[0])
    parser.add_argument("--full", action="store_true", help="the full demo's plan (25 demonstrations)")
    parser.add_argument("--person", choices=sorted(_PATIENT_TRIAL), default="patient-2")
    parser.add_argument("--seeds", type=int, default=1, help="the demo's seed and the N - 1 after it")
    parser.add_argument("--wall-mm", type=float, nargs="+", default=[7.0, 10.0],
                        help="distances from the arc the knife is held within (tolerance 12 mm)")
    parser.add_argument("--evals", type=int, default=400, help="trials per search (each ~0.5 s)")
    parser.add_argument("--law", choices=sorted(LAWS), default=None,
                        help="also this law's command kept along the arc only, with the same wall")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.evals < 1 or any(not 0.0 <= w < 12.0 for w in args.wall_mm):
        parser.error("--seeds and --evals must be >= 1, each wall in [0, 12) mm")
    t0 = time.perf_counter()
    def each(plan, components, i, row):
        if i == 0:
            _print_header(plan, components)
        _print_row(row)

    law = None if args.law is None else LAWS[args.law]
    headroom(args.full, args.person, args.seeds, [w / 1e3 for w in args.wall_mm], args.evals, each, law)
    print(f"  ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
