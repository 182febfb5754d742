"""`rehab fit`: fit the impedance model on synthetic or saved demonstrations and print what it learnt."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from wire.tasks import TASK_NAMES

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``rehab fit`` flags."""
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--synthetic", action="store_true",
                        help="fit on the built-in synthetic demonstration set (the default)")
    source.add_argument("--demos", metavar="DIR", type=Path,
                        help="fit on the .npz trials in DIR (see learner.demonstration_io)")
    parser.add_argument("--task", choices=TASK_NAMES, default="door",
                        help="synthetic task: door (p=q=1, 5x1600) or cake (p=q=2, 25x600); default door")
    parser.add_argument("--components", metavar="K", type=int, default=None,
                        help="number of Gaussian components (default: chosen by BIC over 1..10)")
    parser.add_argument("--seed", type=int, default=0, help="seed for the synthetic data and EM (default 0)")
    parser.add_argument("--out", metavar="FILE", type=Path, help="write the model blob (msgpack) to FILE")


def run(args: argparse.Namespace) -> int:
    """Fit, print K, BIC scores, fit time, model id and a few predictions; 0 on success."""
    from learner.demonstration_io import load_demonstrations
    from learner.impedance_model import ImpedanceModel
    from learner.synthetic import cake_demonstrations, door_demonstrations

    try:
        if args.demos is not None:
            demos, source = load_demonstrations(args.demos), str(args.demos)
        else:
            make = door_demonstrations if args.task == "door" else cake_demonstrations
            demos, source = make(seed=args.seed), f"synthetic {args.task} (seed {args.seed})"
        started = time.perf_counter()
        model = ImpedanceModel(n_components=args.components, random_state=args.seed).fit(demos)
        fit_s = time.perf_counter() - started
    except ValueError as exc:
        print(f"rehab fit: {exc}", file=sys.stderr)
        return 1
    _report(model, demos, source, fit_s)
    if args.out is not None:
        _write(args.out, model.to_bytes())
        print(f"wrote {args.out} ({args.out.stat().st_size} bytes)")
    return 0


def _report(model, demos, source: str, fit_s: float) -> None:
    n = sum(d.n_samples for d in demos)
    print(f"source        : {source}: {len(demos)} trials, {n} samples, p={model.p_}, q={model.q_}")
    scores = model.selection_scores_
    if len(scores) > 1:
        selection = model.provenance_["selection"]
        name = {"heldout_nll": "held-out NLL", "bic": "BIC"}.get(selection["criterion"], selection["criterion"])
        how = f"{selection['folds']} demonstration folds, 1-SE rule" if "folds" in selection else "trial-clock subsample"
        print(f"K by {name:9s}: {model.n_components_}   ({how}; {selection['n_samples']} rows per fit)")
        print(f"{name:14s}: " + "  ".join(f"K={k}: {v:.2f}" for k, v in scores.items()))
    else:
        print(f"K (given)     : {model.n_components_}")
    print(f"fit time      : {fit_s:.3f} s")
    print(f"time range    : {model.time_range_s_[0]:.2f} .. {model.time_range_s_[1]:.2f} s")
    print(f"model_id      : {model.model_id}")
    demo = demos[0]
    hand, t = demo.hand_position_m, demo.elapsed_s
    rows = np.linspace(0, demo.n_samples - 1, 6).astype(int)
    pred = model.predict_detail(hand[rows], t[rows])
    print(f"predictions along trial {demo.trial_id!r} (force N: demonstrated | predicted ± std):")
    for j, i in enumerate(rows):
        shown = "  ".join(
            f"{demo.force_n[i, a]:8.3f} | {pred.mean[j, a]:8.3f} ± {pred.std[j, a]:.3f}" for a in range(model.p_)
        )
        print(f"  t={t[i]:6.2f} s  h={np.round(hand[i], 4).tolist()}  {shown}")
    far = model.predict_detail(hand[rows[2]] + 1.0, t[rows[2]])
    print(f"far off the path (h + 1 m): mean {np.round(far.mean, 3).tolist()} ± {np.round(far.std, 3).tolist()}, "
          f"support {far.support:.2f} (1 = inside the demonstrations, 0 = marginal fallback)")


def _write(path: Path, blob: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(blob)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
