"""The assistance law, studied offline: the quick (or full) demo's reproduction phase in one
process, on real MuJoCo physics, with any ``AdaptivePidSettings`` override (issue 14).

    python -m rehab.law_study door|cake [--full] [--components K] [--seeds N] [--law NAME] [key=value ...]

e.g. ``python -m rehab.law_study cake lag_tolerance_s=0.5 recentre_per_s=1.5``. ``--components``
fits the model at a given K instead of the held-out choice (the full demo's live door once came
out at K = 2); ``--seeds N`` runs each patient on the demo's seed and the N − 1 after it, the
adaptive law against the fixed one on the same seed, and prints the share gains and the
adaptive:fixed ratios of the assist inside the band (both from ``rehab.report``'s comparison).
``--law`` starts from a named law (``clock_band``, ``progress_band``, ``printed``; default: the
service's default). Same seeds and
plans as ``rehab demo`` (door base seed 1, cake 2; demonstrations seed·1000+i; reproduction k:
seed·1000+500+k, the fixed-gain trial on the adaptive trial's seed), the assist's real
controller fed 4-sample batches one stream period late, trials ending on success (checked every
100 ms as the gateway does); measures and claims computed by ``rehab.report`` as the demo's
report computes them. No bus, no second process. By default the command goes straight to the
hand; ``--gateway`` passes it through the gateway's real safety layer (``rehab.hand_path``: hold,
watchdog, re-engage ramp, limits, on the simulated clock) and ``--outages-per-s R [--outage-ms
LO HI] [--loss-seed S]`` (implies ``--gateway``) loses every message sent during seeded outages
of the link, so that trips cost what they cost live (a loaded host: ~10 trips/s, docs/METHOD.md).
The sweep then prints each trial's completion time, watchdog trips, largest assist step and the
cake's path error (its tolerance is the cake's other completion margin). docs/METHOD.md quotes
its figures.
"""

from __future__ import annotations

import argparse
import collections
import time
from dataclasses import fields, replace

import numpy as np

from assist.adaptive_pid import CLOCK_BAND, PROGRESS_BAND, TIME_BAND, AdaptivePidSettings
from assist.controller import AssistController, AssistLaw, PreparedModel
from assist.performance import TrialPerformance
from gateway.trials import COLUMNS, assist_measures
from learner import ImpedanceModel
from learner.time_reference import TimeReference
from rehab.hand_path import HandPath, LinkLoss
from rehab.report import fixed_gain_comparison, task_claims, trial_entry
from simulator.device import SimulatedHD2
from simulator.episode import _cycle, _Log, _n_steps, _record, generate_demonstrations
from simulator.people import NOMINAL_DAMPING_N_S_M, NOMINAL_STIFFNESS_N_M, make_person
from simulator.tasks import make_task
from wire.tasks import DEFAULT_CONTROLLER, FIXED_GAIN_CONTROLLER

# task -> (base seed, demonstrations, impairment sweep), as rehab demo --quick / the full demo
QUICK = {"door": (1, 3, (0.0, 0.75)), "cake": (2, 4, (0.0, 0.75))}
FULL = {"door": (1, 5, (0.0, 0.25, 0.5, 0.75)), "cake": (2, 25, (0.0, 0.25, 0.5, 0.75))}


def fit_model(task_name: str, plan: tuple, components: int | None = None) -> tuple:
    """(task, prepared model, model, force profile, fit seconds) from the plan's demonstrations
    (K by the learner's held-out selection, or ``components``)."""
    seed, n, _ = plan
    task = make_task(task_name)
    t0 = time.perf_counter()
    model = ImpedanceModel(n_components=components, random_state=0, min_trials=2).fit(
        generate_demonstrations(task_name, n_trials=n, seed=seed))
    fit_s = time.perf_counter() - t0
    grid = np.linspace(*model.time_range_s_, 400)
    mean, cov = TimeReference.from_model(model).predict_batch(grid)
    profile = {"axes": list(task.axes), "time_s": grid.tolist(), "mean_n": mean.tolist(),
               "std_n": np.sqrt(np.diagonal(cov, axis1=1, axis2=2)).tolist()}
    prepared = PreparedModel(model, task.axes, NOMINAL_STIFFNESS_N_M, NOMINAL_DAMPING_N_S_M)
    return task, prepared, model, profile, fit_s


def run_trial(task, prepared, person: str | None, seed: int, assist: bool, settings: AdaptivePidSettings,
              impairment: float | None = None, batch: int = 4, delay: int = 1, loss: LinkLoss | None = None,
              reshape=None):  # fmt: skip
    """One reproduction trial: (TrialRecord, performance summary, safety flags per sample or None).

    ``loss`` None: the command goes straight to the hand a stream period late (no safety layer);
    a :class:`rehab.hand_path.LinkLoss` (``NO_LOSS`` for none): through the gateway's safety,
    on a link that loses what is sent during its outages (``rehab.hand_path``). ``reshape``
    (direct path only): ``(time_s, command, position_m) -> command`` rewrites each command before
    it is sent (``rehab.headroom``'s patterns)."""
    if reshape is not None and loss is not None:
        raise ValueError("reshape is for the direct path (loss None)")
    if loss is not None:
        return _run_gateway_trial(task, prepared, person, seed, assist, settings, impairment, batch, delay, loss)
    controller = AssistController(settings, AssistLaw())
    controller.set_model(prepared)
    controller.start_trial(1, assist)
    perf = TrialPerformance()
    in_flight = collections.deque([(0.0, 0.0, 0.0)] * delay)  # commands on their way back
    applied = [(0.0, 0.0, 0.0)]
    count = [0]
    axes = list(task.axes)

    def assist_fn(reading, t):
        out = controller.step(1, t, reading.position_m, reading.velocity_m_s, reading.acceleration_m_s2,
                              reading.force_n, applied[0])  # fmt: skip
        if out.expected_force_n is not None:
            perf.add([reading.force_n[a] for a in axes], [applied[0][a] for a in axes],
                     out.expected_force_n, out.sigma_n)  # fmt: skip
        count[0] += 1
        if count[0] % batch == 0:  # one command per state message, applied a period later
            in_flight.append(out.force_n if reshape is None else reshape(t, out.force_n, reading.position_m))
            applied[0] = in_flight.popleft()
        return np.array(applied[0])

    who = make_person(person if impairment is None else "patient-1", task, impairment, 0.0, seed)
    device = SimulatedHD2()
    device.reset(task, who, seed)
    n = _n_steps(device, task.time_limit_s)
    log = _Log(n)
    for _ in range(n):
        _cycle(device, task, assist_fn, log)
        if log.n % 100 == 0 and _completed(task, log):
            break
    return _record(task, who, seed, log, {"mode": "offline"}), perf.summary(), None


def _completed(task, log) -> bool:
    return task.evaluate(log.time_s[:log.n], log.arrays["position_m"][:log.n], log.arrays["force_n"][:log.n]).completed


def _run_gateway_trial(task, prepared, person, seed, assist, settings, impairment, batch, delay, loss):
    """``run_trial`` through the gateway's safety (``rehab.hand_path.HandPath``): each cycle as
    ``gateway.loop.GatewayCore.cycle`` runs it — the commands arrived offered to safety, the task
    force rendered, safety's applied force (task + assist) to the device; the assist steps every
    sample of a batch that reaches it, with the assist safety applied at each, and answers the
    batch's last sample."""
    controller = AssistController(settings, AssistLaw())
    controller.set_model(prepared)
    controller.start_trial(1, assist)
    perf = TrialPerformance()
    axes = list(task.axes)
    who = make_person(person if impairment is None else "patient-1", task, impairment, 0.0, seed)
    device = SimulatedHD2()
    device.reset(task, who, seed)
    n = _n_steps(device, task.time_limit_s)
    path = HandPath(outages=loss.outages(n * device.dt_s, seed), batch=batch, delay=delay,
                    rate_hz=1.0 / device.dt_s)  # fmt: skip
    log = _Log(n)
    flags = np.zeros(n, dtype=np.int64)  # safety's flags, as the gateway's record keeps them
    rows = []  # the batch being filled: (reading, assist applied at it)
    for seq in range(1, n + 1):
        reading = device.read()
        now_s = seq * device.dt_s  # the gateway's clock: one period per cycle
        task_force = task.render(reading.position_m, reading.velocity_m_s, reading.time_s)
        out = path.cycle(seq, now_s, task_force, reading.velocity_m_s, assist)
        applied_assist = tuple(out.assist_force_n)
        device.apply_force(np.array(out.applied_force_n))
        flags[log.n] = out.flags
        log.add(reading, task_force, np.array(applied_assist))
        device.step()
        rows.append((reading, applied_assist))
        if seq % batch == 0:
            if path.state_arrives(now_s):
                for r, a in rows:
                    step = controller.step(1, r.time_s, r.position_m, r.velocity_m_s, r.acceleration_m_s2,
                                           r.force_n, a)  # fmt: skip
                    if step.expected_force_n is not None:
                        perf.add([r.force_n[j] for j in axes], [a[j] for j in axes], step.expected_force_n,
                                 step.sigma_n)  # fmt: skip
                path.send(seq, step.force_n)
            rows = []
        if log.n % 100 == 0 and _completed(task, log):
            break
    return _record(task, who, seed, log, {"mode": "offline-gateway"}), perf.summary(), flags[:log.n]


def _entry(rec, perf: dict, profile: dict, person: str, assist: bool, controller: str,
           impairment: float | None, flags=None) -> dict:  # fmt: skip
    rows = np.zeros((rec.time_s.size, len(COLUMNS)))
    if flags is not None:  # through the gateway's safety: its trips counted as the gateway counts them
        rows[:, COLUMNS.index("flags")] = flags
    for j, axis in enumerate("xyz"):
        rows[:, COLUMNS.index(f"assist_force_n_{axis}")] = rec.assist_force_n[:, j]
    metrics = {**perf, "completed": rec.metrics.completed, "completion_time_s": rec.metrics.completion_time_s,
               "score": float(rec.metrics.score), "path_error_m": float(rec.metrics.path_error_m),
               **assist_measures(rows)}  # fmt: skip
    idx = np.arange(0, rec.time_s.size, 10)  # 100 Hz, as the demo's samples
    samples = {"time_s": rec.time_s[idx].tolist(), "force_n": rec.force_n[idx].tolist(),
               "assist_force_n": rec.assist_force_n[idx].tolist(), "position_m": rec.position_m[idx].tolist()}
    entry = trial_entry(person, assist, {"trial_id": "offline", "metrics": metrics}, samples, profile,
                        impairment, controller)  # fmt: skip
    entry["path_error_m"] = metrics["path_error_m"]  # the cake's margin is its path tolerance as much as its time
    return entry


def experiment(task_name: str, adaptive: AdaptivePidSettings, full: bool = False,
               components: int | None = None, loss: LinkLoss | None = None) -> dict:  # fmt: skip
    """The demo's reproduction set for one task: each patient unassisted, adaptive and fixed
    (same seed), the healthy control, the impairment sweep; with the report's claims."""
    plan = (FULL if full else QUICK)[task_name]
    task, prepared, model, profile, fit_s = fit_model(task_name, plan, components)
    fixed = replace(adaptive, adaptive=False)
    seed, _, levels = plan
    entries, sweep, k = [], [], 0

    def go(person, assist, controller=DEFAULT_CONTROLLER, impairment=None):
        nonlocal k
        if controller == FIXED_GAIN_CONTROLLER:
            k -= 1  # the fixed-gain trial repeats the adaptive one's seed
        rec, perf, flags = run_trial(task, prepared, person, seed * 1000 + 500 + k, assist,
                                     fixed if controller == FIXED_GAIN_CONTROLLER else adaptive, impairment,
                                     loss=loss)  # fmt: skip
        k += 1
        name = f"impairment-{impairment:.2f}" if impairment is not None else person
        entries.append(_entry(rec, perf, profile, name, assist, controller, impairment, flags))
        return entries[-1]

    for person in ("patient-1", "patient-2"):
        go(person, False)
        go(person, True)
        go(person, True, FIXED_GAIN_CONTROLLER)
    go("healthy", True)
    for level in levels:
        e = go(None, True, impairment=level)
        sweep.append({"impairment": level, "completed": e["completed"], "mean_assist_n": e["mean_assist_n"],
                      "peak_assist_n": e["peak_assist_n"], "patient_share": e["patient_share"]})  # fmt: skip
    return {"task": task_name, "components": int(model.n_components_), "fit_s": fit_s,
            "entries": entries, "sweep": sweep, "claims": task_claims(entries, sweep)}


#: Named laws ``--law`` starts from (the overrides apply to it): the default, the two band laws
#: it replaced (assist.adaptive_pid) and eq. 12 as printed.
LAWS = {"default": AdaptivePidSettings(), "clock_band": CLOCK_BAND, "time_band": TIME_BAND,
        "progress_band": PROGRESS_BAND,
        "printed": AdaptivePidSettings(coupling="gains")}

#: Where each patient's assisted trials sit in the demo's order of reproductions (see experiment).
_PATIENT_TRIAL = {"patient-1": 1, "patient-2": 3}


def seed_sweep(task_name: str, adaptive: AdaptivePidSettings, n_seeds: int, full: bool = False,
               components: int | None = None, loss: LinkLoss | None = None) -> dict:  # fmt: skip
    """Each patient on the demo's seed and the ``n_seeds`` − 1 after it: the adaptive law's
    patient share gain over the fixed law on the same person, seed and model (None where either
    trial did not complete)."""
    plan = (FULL if full else QUICK)[task_name]
    task, prepared, model, profile, _ = fit_model(task_name, plan, components)
    fixed = replace(adaptive, adaptive=False)
    gains: dict[str, list] = {}
    for person, k in _PATIENT_TRIAL.items():
        first = plan[0] * 1000 + 500 + k
        for seed in range(first, first + n_seeds):
            pair = []
            for settings, controller in ((adaptive, DEFAULT_CONTROLLER), (fixed, FIXED_GAIN_CONTROLLER)):
                rec, perf, flags = run_trial(task, prepared, person, seed, True, settings, loss=loss)
                pair.append(_entry(rec, perf, profile, person, True, controller, None, flags))
            # the report's own comparison (rehab.report.fixed_gain_comparison) on this seed
            claims = fixed_gain_comparison([person], {person: pair[0]}, {person: pair[1]})
            share = claims["adaptive_leaves_patient_larger_share_than_fixed"]["by_patient"][person]
            inside = claims["adaptive_assists_less_inside_band_than_fixed"]["by_patient"][person]
            rough = claims["adaptive_no_rougher_than_fixed"]["by_patient"][person]
            both = share["both_complete"]
            gains.setdefault(person, []).append({
                "seed": seed, "adaptive": pair[0]["patient_share"] if pair[0]["completed"] else None,
                "fixed": pair[1]["patient_share"] if pair[1]["completed"] else None,
                "gain": share["gain"] if both else None, "inside_ratio": inside["ratio"] if both else None,
                "holds": bool(share["holds"] and inside["holds"]),
                "max_assist_step_n": [e["max_assist_step_n"] for e in pair],
                # the completion margin and what the path cost (None: not through the gateway)
                "completion_s": [e["completion_time_s"] if e["completed"] else None for e in pair],
                "score": [e["score"] for e in pair], "watchdog_trips": [e["watchdog_trips"] for e in pair],
                "path_error_m": [e["path_error_m"] for e in pair],
                "rough_ratio": rough["ratio"], "rough_holds": bool(rough["holds"])})
    return {"task": task_name, "components": int(model.n_components_), "gains": gains}


def _print_sweep(result: dict) -> None:
    print(f"\n== {result['task']}: K={result['components']}, per seed: share gain adaptive - fixed "
          f"/ adaptive:fixed assist inside the band")  # fmt: skip
    for person, rows in result["gains"].items():
        done = [r["gain"] for r in rows if r["gain"] is not None]
        ratios = [r["inside_ratio"] for r in rows if r["inside_ratio"] is not None]
        cells = " ".join("  n/c " if r["gain"] is None else f"{r['gain']:+.3f}" for r in rows)
        ratio_cells = " ".join("  -   " if r["inside_ratio"] is None else f"{r['inside_ratio']:6.3f}" for r in rows)
        summary = (f"min {min(done):+.3f} median {float(np.median(done)):+.3f} max {max(done):+.3f}, "
                   f">= 0.05 on {sum(g >= 0.05 for g in done)}; inside ratio max {max(ratios, default=float('nan')):.3f}; "
                   f"both criteria on {sum(r['holds'] for r in rows)}") if done else "none completed"  # fmt: skip
        print(f"  {person}: {cells}\n    inside: {ratio_cells}\n    {len(done)}/{len(rows)} both completed; {summary}")
        rough = " ".join("  -   " if r["rough_ratio"] is None else f"{r['rough_ratio']:6.3f}" for r in rows)
        print(f"    adaptive:fixed assist variation per s: {rough} (no rougher on {sum(r['rough_holds'] for r in rows)})")
        for law, i in (("adaptive", 0), ("fixed", 1)):
            times = " ".join(f"{r['completion_s'][i]:6.2f}" if r["completion_s"][i] is not None
                             else f"s{r['score'][i]:.3f}" for r in rows)  # fmt: skip
            trips = " ".join(f"{r['watchdog_trips'][i]:5d}" for r in rows)
            steps = max(r["max_assist_step_n"][i] for r in rows)
            paths = " ".join(f"{r['path_error_m'][i] * 1e3:5.1f}" for r in rows)
            print(f"    {law:8s} completion s (sX: not completed, score X): {times}   trips: {trips}   "
                  f"largest step {steps:.3f} N/ms   path error mm: {paths}")  # fmt: skip


def _overrides(pairs: list[str]) -> dict:
    known = {f.name: f.type for f in fields(AdaptivePidSettings)}
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in known:
            raise SystemExit(f"not an AdaptivePidSettings override: {pair!r} (known: {sorted(known)})")
        kind = str(known[key])
        out[key] = value.lower() in ("1", "true", "yes") if "bool" in kind else (value if "str" in kind else float(value))
    return out


def _print(result: dict) -> None:
    def f(v, d=3):
        return "  -  " if v is None else f"{v:.{d}f}"

    print(f"\n== {result['task']}: K={result['components']}, fit {result['fit_s']:.2f} s")
    print(f"  {'person':16s} {'law':8s} done  t(s)   share  mean   in-band inside outside step/ms trips")
    for e in result["entries"]:
        print(f"  {e['person']:16s} {e['controller'] or '-':8s} {'Y' if e['completed'] else 'n'}     "
              f"{f(e['completion_time_s'], 1):>5s} {f(e['patient_share'])}  {f(e['mean_assist_n'])}  "
              f"{f(e['in_band_fraction'])}   {f(e['mean_assist_inside_band_n'])}  "
              f"{f(e['mean_assist_outside_band_n'])}  {f(e['max_assist_step_n'])}  "
              f"{'-' if e['watchdog_trips'] is None else e['watchdog_trips']}")  # fmt: skip
    for name, claim in result["claims"].items():
        print(f"  {name}: {'holds' if claim['holds'] else 'DOES NOT HOLD'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rehab.law_study", description=__doc__.split("\n\n")[0])
    parser.add_argument("task", choices=sorted(QUICK))
    parser.add_argument("overrides", nargs="*", help="AdaptivePidSettings key=value")
    parser.add_argument("--full", action="store_true", help="the full demo's plan (slower)")
    parser.add_argument("--components", type=int, default=None, help="fit at this K (default: held-out choice)")
    parser.add_argument("--seeds", type=int, default=0, help="share gains of each patient over this many seeds")
    parser.add_argument("--law", choices=sorted(LAWS), default="default",
                        help="the settings the overrides apply to (default: the service's default law)")
    parser.add_argument("--gateway", action="store_true",
                        help="commands through the gateway's safety (rehab.hand_path), no loss unless --outages-per-s")
    parser.add_argument("--outages-per-s", type=float, default=0.0,
                        help="link outages per second (Poisson; implies --gateway): what is sent during one is lost")
    parser.add_argument("--outage-ms", type=float, nargs=2, default=LinkLoss().outage_ms, metavar=("LO", "HI"),
                        help="outage lengths, drawn uniformly from [LO, HI] ms")
    parser.add_argument("--loss-seed", type=int, default=0, help="the loss model's seed (with each trial's)")
    args = parser.parse_intermixed_args(argv)
    settings = replace(LAWS[args.law], **_overrides(args.overrides))
    loss = (LinkLoss(args.outages_per_s, tuple(args.outage_ms), args.loss_seed)
            if args.gateway or args.outages_per_s > 0 else None)  # fmt: skip
    if args.seeds > 0:
        _print_sweep(seed_sweep(args.task, settings, args.seeds, args.full, args.components, loss=loss))
    else:
        _print(experiment(args.task, settings, args.full, args.components, loss=loss))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
