"""``rehab simulate``: the paper's demonstration sets on the simulated HD2, saved and fitted.

    rehab simulate --task door|cake|both --out DIR [--seed N] [--trials N] [--realtime-factor]

For each task: generate the therapist set (door 5 × 16 s, cake 25 × 6 s, logged at 100 Hz),
write it with ``learner.demonstration_io.save_demonstrations`` to ``DIR/<task>/``, fit
``learner.impedance_model.ImpedanceModel`` (K chosen by held-out demonstrations, see
``learner.selection``), save the model to ``DIR/<task>_model.bin`` and a summary to
``DIR/<task>_summary.json``, and print K, the selection scores and the fit quality (RMSE of the GMR mean against the recorded force; share of samples
within ±2σ). ``--realtime-factor`` times how much faster than real time one device steps.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from wire.tasks import TASK_NAMES

__all__ = ["add_arguments", "run", "fit_quality"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``rehab simulate``'s options on ``parser``."""
    parser.add_argument("--task", choices=(*TASK_NAMES, "both"), default="both")
    parser.add_argument("--out", type=Path, default=None, help="output directory (sets, models, summaries)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the demonstration set (default 0)")
    parser.add_argument("--trials", type=int, default=None,
                        help="demonstrations per task (default: the paper's, door 5 and cake 25)")
    parser.add_argument("--realtime-factor", action="store_true",
                        help="measure and print how many times faster than real time one device steps")


def fit_quality(model, demos) -> dict:
    """RMSE (p,) N of the GMR mean vs the recorded force, and the share of samples within ±2σ."""
    force = np.vstack([d.force_n for d in demos])
    hand = np.vstack([d.hand_position_m for d in demos])
    t = np.concatenate([d.elapsed_s for d in demos])
    mean, cov = model.predict(hand, t)
    std = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
    err = force - mean
    return {
        "rmse_n": np.sqrt(np.mean(err**2, axis=0)).tolist(),
        "force_std_n": np.std(force, axis=0).tolist(),
        "within_2sigma": np.mean(np.abs(err) <= 2.0 * std, axis=0).tolist(),
        "n_samples": int(force.shape[0]),
    }


def _eq2_error_m(demos) -> float:
    return float(max(np.max(np.abs(d.hand_position_m - d.true_hand_position_m)) for d in demos))


def _simulate_task(task_name: str, out: Path, seed: int, trials: int | None) -> dict:
    from learner.demonstration_io import save_demonstrations
    from learner.impedance_model import ImpedanceModel
    from simulator.episode import generate_demonstrations

    demos = generate_demonstrations(task_name, trials, seed)
    save_demonstrations(out / task_name, demos)
    model = ImpedanceModel(random_state=seed).fit(demos)
    (out / f"{task_name}_model.bin").write_bytes(model.to_bytes())
    completed = sum(bool(d.meta.get("completed")) for d in demos)
    summary = {
        "task": task_name, "trials": len(demos), "seed": seed,
        "samples_per_trial": [d.n_samples for d in demos], "completed": completed,
        "n_components": int(model.n_components_),
        "selection_criterion": model.provenance_["selection"]["criterion"],
        "selection_scores": {str(k): float(v) for k, v in sorted(model.selection_scores_.items())},
        "eq2_max_error_m": _eq2_error_m(demos),
        **fit_quality(model, demos),
    }
    (out / f"{task_name}_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _print_summary(s: dict) -> None:
    fmt = lambda xs: "[" + ", ".join(f"{x:.3f}" for x in xs) + "]"  # noqa: E731
    print(f"{s['task']}: {s['trials']} demonstrations × ~{int(np.mean(s['samples_per_trial']))} samples at 100 Hz "
          f"({s['completed']}/{s['trials']} completed the task)")
    name = {"heldout_nll": "held-out NLL per sample", "bic": "BIC"}.get(s["selection_criterion"], s["selection_criterion"])
    print(f"  K = {s['n_components']}   {name}: " + ", ".join(f"K={k}: {v:.2f}" for k, v in s["selection_scores"].items()))
    print(f"  fit: RMSE {fmt(s['rmse_n'])} N (force std {fmt(s['force_std_n'])} N), "
          f"within ±2σ {fmt(s['within_2sigma'])}")
    print(f"  eq. 2 hand estimate vs true hand (nominal Γ, Ψ): max error {s['eq2_max_error_m'] * 1e3:.3f} mm")


def run(args: argparse.Namespace) -> int:
    """Run ``rehab simulate``; returns the process exit code."""
    if args.out is None and not args.realtime_factor:
        print("rehab simulate: give --out DIR and/or --realtime-factor", file=sys.stderr)
        return 2
    if args.trials is not None and args.trials < 2:
        print(f"rehab simulate: --trials must be >= 2 to fit a model; got {args.trials}", file=sys.stderr)
        return 2
    if args.realtime_factor:
        from simulator.episode import measure_realtime_factor

        import time

        for label, clock in (("wall clock", time.perf_counter), ("process CPU time", time.process_time)):
            step = measure_realtime_factor(2.0, clock=clock)
            cycle = measure_realtime_factor(2.0, full_cycle=True, clock=clock)
            print(f"real-time factor ({label}): device step {step:.0f}× (target ≥ 100×); "
                  f"full offline cycle (read, render, log, step) {cycle:.0f}×")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        tasks = TASK_NAMES if args.task == "both" else (args.task,)
        for task_name in tasks:
            _print_summary(_simulate_task(task_name, args.out, args.seed, args.trials))
    return 0
