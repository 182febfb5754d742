"""The demo's report: per-trial measures, the paper's claims as numbers, figures, a summary.

Pure functions over what the REST API returned (trials with metrics, time series, the model's
profile), plus the figure and file writers at the bottom. The claims are checked, not assumed:
each carries the numbers it was decided on.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from gateway.trials import finite_number
from wire.tasks import DEFAULT_CONTROLLER, FIXED_GAIN_CONTROLLER

__all__ = ["band_at", "trial_entry", "task_claims", "fixed_gain_comparison", "write_report"]

BAND_SIGMAS = 2.0
#: The adaptive law must leave each patient at least this much more of the work than the
#: fixed-gain law on the same person, seed and model (patient share, both trials completed) ...
SHARE_MARGIN = 0.05
#: ... and give at most this fraction of the fixed law's mean assistance while the patient's own
#: force is inside the therapist's band.
INSIDE_BAND_RATIO = 0.5
#: The healthy control receives less than this fraction of the patients' mean assistance.
HEALTHY_RATIO = 0.10
#: The adaptive law's assist may vary at most this many times as much per second as the fixed
#: law's on the same trial (the smoothness criterion of tests/physics/test_assist_on_physics.py).
ROUGHNESS_RATIO = 1.5


def band_at(profile: dict, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The therapist's expected force and σ (n, p) at times (n,), from the model's E[r|t] grid."""
    grid = np.asarray(profile["time_s"], dtype=float)
    mean = np.asarray(profile["mean_n"], dtype=float)
    std = np.asarray(profile["std_n"], dtype=float)
    t = np.clip(np.asarray(time_s, dtype=float), grid[0], grid[-1])
    mu = np.stack([np.interp(t, grid, mean[:, j]) for j in range(mean.shape[1])], axis=1)
    sd = np.stack([np.interp(t, grid, std[:, j]) for j in range(std.shape[1])], axis=1)
    return mu, sd


def _series(samples: dict, axes: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(samples["time_s"] if "time_s" in samples else samples["trial_time_s"], dtype=float)
    f = np.asarray(samples["force_n"], dtype=float)[:, axes]
    a = np.asarray(samples.get("assist_force_n", np.zeros((t.size, 3))), dtype=float)[:, axes]
    x = np.asarray(samples["position_m"], dtype=float)[:, axes]
    return t, f, a, x


def sample_measures(samples: dict, profile: dict) -> dict:
    """Measures recomputed from a trial's time series (used where the live ones are missing,
    and for the assistance inside / outside the therapist's band, which only the series shows)."""
    axes = list(profile["axes"])
    t, f, a, _ = _series(samples, axes)
    if t.size == 0:
        return {}
    mu, sd = band_at(profile, t)
    patient_err = mu - f
    inside = np.all(np.abs(patient_err) <= BAND_SIGMAS * sd, axis=1)
    total_err = patient_err - a
    assist = np.linalg.norm(a, axis=1)
    duration = float(t[-1] - t[0])
    patient = np.linalg.norm(f, axis=1)
    total = patient.sum() + assist.sum()
    return {
        "force_rmse_n": float(np.sqrt(np.mean(np.sum(total_err**2, axis=1)))),
        "in_band_fraction": float(np.mean(np.all(np.abs(total_err) <= BAND_SIGMAS * sd, axis=1))),
        "patient_force_rmse_n": float(np.sqrt(np.mean(np.sum(patient_err**2, axis=1)))),
        "patient_in_band_fraction": float(np.mean(inside)),
        "mean_assist_n": float(assist.mean()),
        "peak_assist_n": float(assist.max()),
        "patient_share": float(patient.sum() / total) if total > 0 else 1.0,
        "mean_assist_inside_band_n": float(assist[inside].mean()) if inside.any() else None,
        "mean_assist_outside_band_n": float(assist[~inside].mean()) if (~inside).any() else None,
        "share_of_samples_outside_band": float(np.mean(~inside)),
        # how much the assist moves, per second of trial (an oscillation shows as a large value)
        "assist_variation_n_per_s": float(np.linalg.norm(np.diff(a, axis=0), axis=1).sum() / duration)
        if duration > 0 else None,
    }


_LIVE = ("force_rmse_n", "in_band_fraction", "patient_force_rmse_n", "patient_in_band_fraction",
         "mean_assist_n", "peak_assist_n", "patient_share")


def trial_entry(person: str, assist: bool, trial: dict, samples: dict | None, profile: dict,
                impairment: float | None = None, controller: str = DEFAULT_CONTROLLER) -> dict:
    """One row of ``report.json``'s ``trials``: the API's live measures, the series' extras."""
    metrics = dict(trial.get("metrics") or {})
    from_series = sample_measures(samples, profile) if samples else {}
    entry: dict[str, Any] = {
        "person": person, "assist": bool(assist), "controller": controller if assist else None,
        "impairment": impairment, "trial_id": trial.get("trial_id"),
        "completed": bool(metrics.get("completed", False)),
        "completion_time_s": metrics.get("completion_time_s"), "score": metrics.get("score"),
        "peak_force_n": metrics.get("peak_force_n"),
    }
    for key in _LIVE:
        live = metrics.get(key)
        entry[key] = float(live) if isinstance(live, (int, float)) and math.isfinite(live) else from_series.get(key)
    entry["measures_source"] = "live" if all(isinstance(metrics.get(k), (int, float)) for k in _LIVE) else "series"
    for key in ("mean_assist_inside_band_n", "mean_assist_outside_band_n", "share_of_samples_outside_band",
                "assist_variation_n_per_s"):
        entry[key] = from_series.get(key)
    # continuity of the assistance, from the gateway's own 1 kHz record (gateway.trials)
    for key in ("watchdog_trips", "assist_dropouts", "watchdog_dropouts", "max_assist_step_n",
                "law_assist_variation_n_per_s"):
        value = metrics.get(key)
        entry[key] = value if isinstance(value, (int, float)) else None
    return entry


def _find(trials: list[dict], person: str, assist: bool, controller: str = DEFAULT_CONTROLLER) -> dict | None:
    for t in trials:
        if t["person"] == person and t["assist"] == assist and (not assist or t["controller"] == controller) \
                and t.get("impairment") is None:
            return t
    return None


def task_claims(trials: list[dict], sweep: list[dict]) -> dict:
    """The paper's qualitative claims for one task, decided on the measured numbers."""
    patients = sorted({t["person"] for t in trials if t["person"].startswith("patient")})
    claims: dict[str, Any] = {}
    unassisted = {p: _find(trials, p, False) for p in patients}
    assisted = {p: _find(trials, p, True) for p in patients}
    # Over no patient at all (a run that failed before its trials) nothing holds: all() of
    # nothing is True, and a report must never say a claim holds on no evidence.
    claims["patients_fail_unassisted"] = {
        "holds": bool(patients) and all(t is not None and not t["completed"] for t in unassisted.values()),
        "completed": {p: (t["completed"] if t else None) for p, t in unassisted.items()}}
    claims["patients_complete_assisted"] = {
        "holds": bool(patients) and all(t is not None and t["completed"] for t in assisted.values()),
        "completed": {p: (t["completed"] if t else None) for p, t in assisted.items()}}
    inside_outside = {}
    for p, t in assisted.items():
        if t is not None:
            inside_outside[p] = {"inside_n": t["mean_assist_inside_band_n"], "outside_n": t["mean_assist_outside_band_n"]}
    claims["assistance_larger_outside_band"] = {
        "holds": bool(inside_outside) and all(
            v["outside_n"] is not None and (v["inside_n"] is None or v["outside_n"] > v["inside_n"])
            for v in inside_outside.values()),
        "mean_assist": inside_outside}
    healthy = _find(trials, "healthy", True)
    patient_assist = [t["mean_assist_n"] for t in assisted.values() if t is not None and t["mean_assist_n"] is not None]
    if healthy is not None and patient_assist:
        # Little = under HEALTHY_RATIO of what the patients receive on average; the ratio to the
        # least-assisted patient is reported beside it.
        mean_patient = sum(patient_assist) / len(patient_assist)
        ratio = healthy["mean_assist_n"] / max(mean_patient, 1e-9)
        claims["healthy_receives_little_assistance"] = {
            "holds": ratio < HEALTHY_RATIO, "criterion": f"ratio < {HEALTHY_RATIO}",
            "healthy_mean_assist_n": healthy["mean_assist_n"],
            "patients_mean_assist_n": mean_patient, "ratio": ratio,
            "least_assisted_patient_mean_assist_n": min(patient_assist),
            "ratio_to_least_assisted": healthy["mean_assist_n"] / max(min(patient_assist), 1e-9)}
    if len(sweep) >= 2:
        ordered = sorted(sweep, key=lambda s: s["impairment"])
        values = [s["mean_assist_n"] for s in ordered]
        claims["assistance_grows_with_impairment"] = {
            "holds": all(b >= a - 0.05 for a, b in zip(values, values[1:])) and values[-1] > values[0],
            "impairment": [s["impairment"] for s in ordered], "mean_assist_n": values}
    nominal = [t for t in trials if t["assist"] and t.get("impairment") is None]
    if nominal:
        def by_trial(key: str) -> dict:
            return {f"{t['person']}/{t.get('controller')}": t.get(key) for t in nominal}

        # What the patient's hand feels must not chatter: in no nominal assisted trial may the
        # assist drop out because commands came late or not at all (a fall of the assist while
        # the watchdog acts; a missing measure is not a zero).
        claims["assistance_never_drops_out"] = {
            "holds": all(t.get("watchdog_dropouts") == 0 for t in nominal),
            "watchdog_dropouts": by_trial("watchdog_dropouts"),
            "watchdog_trips": by_trial("watchdog_trips"),
            "max_assist_step_n": max((t.get("max_assist_step_n") or 0.0) for t in nominal),
            # the largest change of the applied assist between two 1 kHz samples (N per ms)
            "max_assist_step_n_by_trial": by_trial("max_assist_step_n")}
        # The same fall whatever its cause, the control law's own included (reported beside it:
        # a law that releases its help within 20 ms is felt at the hand too).
        claims["assistance_never_falls_abruptly"] = {
            "holds": all(t.get("assist_dropouts") == 0 for t in nominal),
            "falls": by_trial("assist_dropouts"), "of_which_watchdog": by_trial("watchdog_dropouts")}
    claims.update(fixed_gain_comparison(patients, assisted, {p: _find(trials, p, True, FIXED_GAIN_CONTROLLER) for p in patients}))
    return claims


def _ratio(a, b) -> float | None:
    return None if a is None or b is None or b <= 0 else a / b


def fixed_gain_comparison(patients: list[str], adaptive: dict, fixed: dict) -> dict:
    """The adaptive law against the fixed-gain law, patient by patient (same person, seed and
    model): both trials must be complete for either claim to hold, and a missing measure never
    holds. Returns the three claims (empty without a single adaptive/fixed pair)."""
    pairs = {p: (adaptive.get(p), fixed.get(p)) for p in patients
             if adaptive.get(p) is not None and fixed.get(p) is not None}
    if not pairs:
        return {}
    share, inside, rough = {}, {}, {}
    for p, (a, f) in pairs.items():
        both = bool(a["completed"] and f["completed"])
        gain = None if a["patient_share"] is None or f["patient_share"] is None \
            else a["patient_share"] - f["patient_share"]
        share[p] = {"both_complete": both, "adaptive_patient_share": a["patient_share"],
                    "fixed_patient_share": f["patient_share"], "gain": gain,
                    "adaptive_mean_assist_n": a["mean_assist_n"], "fixed_mean_assist_n": f["mean_assist_n"],
                    "holds": both and gain is not None and gain >= SHARE_MARGIN}
        ratio = _ratio(a.get("mean_assist_inside_band_n"), f.get("mean_assist_inside_band_n"))
        inside[p] = {"both_complete": both, "adaptive_inside_band_n": a.get("mean_assist_inside_band_n"),
                     "fixed_inside_band_n": f.get("mean_assist_inside_band_n"), "ratio": ratio,
                     "holds": both and ratio is not None and ratio <= INSIDE_BAND_RATIO}
        # The law's own movement when the gateway's record gives it (the watchdog's trips and
        # re-engage ramps left out: gateway.trials.assist_measures), else the 100 Hz series'.
        measure = "law_assist_variation_n_per_s" if finite_number(a.get("law_assist_variation_n_per_s")) \
            and finite_number(f.get("law_assist_variation_n_per_s")) else "assist_variation_n_per_s"  # fmt: skip
        variation = _ratio(a.get(measure), f.get(measure))
        rough[p] = {"measure": measure, "adaptive_variation_n_per_s": a.get(measure),
                    "fixed_variation_n_per_s": f.get(measure), "ratio": variation,
                    "series_ratio": _ratio(a.get("assist_variation_n_per_s"),  # 100 Hz, trips included
                                           f.get("assist_variation_n_per_s")),
                    "adaptive_watchdog_trips": a.get("watchdog_trips"), "fixed_watchdog_trips": f.get("watchdog_trips"),
                    "adaptive_max_assist_step_n": a.get("max_assist_step_n"),
                    "fixed_max_assist_step_n": f.get("max_assist_step_n"),
                    "holds": variation is not None and variation <= ROUGHNESS_RATIO}
    return {
        "adaptive_leaves_patient_larger_share_than_fixed": {
            "holds": all(v["holds"] for v in share.values()), "criterion": f"gain >= {SHARE_MARGIN}, both complete",
            "by_patient": share},
        "adaptive_assists_less_inside_band_than_fixed": {
            "holds": all(v["holds"] for v in inside.values()),
            "criterion": f"adaptive/fixed mean assist inside the band <= {INSIDE_BAND_RATIO}, both complete",
            "by_patient": inside},
        "adaptive_no_rougher_than_fixed": {
            "holds": all(v["holds"] for v in rough.values()),
            "criterion": f"adaptive/fixed variation per second of the law's assist (the watchdog's trips and "
                         f"re-engage ramps left out) <= {ROUGHNESS_RATIO}", "by_patient": rough},
    }


# ---------------------------------------------------------------------------------------------
# figures and files

_COLORS = {"therapist": "#444444", "patient-1": "#1f77b4", "patient-2": "#2ca02c", "healthy": "#ff7f0e"}
_AXIS = "xyz"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _selection_panel(ax, selection: dict) -> None:
    """The component-selection curve (held-out NLL or BIC against K), the chosen K marked."""
    key = "heldout_nll" if "heldout_nll" in selection else "bic"
    ks, values = selection.get("k") or [], selection.get(key) or []
    ax.plot(ks, values, "o-", color="#444444", ms=3)
    chosen = selection.get("chosen_k")
    if chosen in ks:
        ax.plot([chosen], [values[ks.index(chosen)]], "o", color="#d62728", ms=7, label=f"chosen K = {chosen}")
        ax.legend(fontsize=7)
    if key == "heldout_nll" and selection.get("standard_error") is not None and values:
        ax.axhline(min(values) + selection["standard_error"], color="#bbbbbb", lw=0.8, ls="--")
    ax.set_xlabel("K (components)")
    ax.set_ylabel("held-out NLL per sample" if key == "heldout_nll" else "BIC")
    folds = selection.get("folds")
    ax.set_title("K by held-out demonstrations" + (f" ({folds} folds, 1-SE rule)" if folds else "")
                 if key == "heldout_nll" else "K by BIC", fontsize=9)


def figure_model(task: str, profile: dict, demos: list[dict], path: Path, selection: dict | None = None) -> None:
    """Fig. 2: what the model learnt — E[r|h,t] surface (1-D task) or E[r|t] ± 2σ per axis —
    and, given the model's ``selection`` provenance, the curve K was chosen on."""
    plt = _plt()
    axes = list(profile["axes"])
    surface = profile.get("surface")
    extra = 1 if selection and selection.get("k") else 0
    if surface:
        fig = plt.figure(figsize=(11 + 4 * extra, 4.2))
        ax3 = fig.add_subplot(1, 2 + extra, 1, projection="3d")
        hh, tt = np.meshgrid(surface["hand_m"], surface["time_s"])
        mean, std = np.asarray(surface["mean_n"]), np.asarray(surface["std_n"])
        ax3.plot_surface(hh * 100, tt, mean, cmap="viridis", alpha=0.8, linewidth=0)
        for d in demos:
            t, f, _, x = _series(d, axes)
            ax3.plot(x[:, 0] * 100, t, f[:, 0], color="k", lw=0.6)
        ax3.set_xlabel("hand position h (cm)"), ax3.set_ylabel("time t (s)"), ax3.set_zlabel("force r (N)")
        ax3.set_title(f"{task}: GMR mean E[r | h, t] and demonstrations")
        ax = fig.add_subplot(1, 2 + extra, 2)
        im = ax.pcolormesh(hh * 100, tt, std, shading="auto", cmap="magma")
        fig.colorbar(im, ax=ax, label="σ (N)")
        ax.set_xlabel("hand position h (cm)"), ax.set_ylabel("time t (s)"), ax.set_title("variability σ(h, t)")
    else:
        fig, ax_list = plt.subplots(1, len(axes) + extra, figsize=(4.2 * (len(axes) + extra), 3.6), squeeze=False)
        grid = np.asarray(profile["time_s"])
        mean, std = np.asarray(profile["mean_n"]), np.asarray(profile["std_n"])
        for j, ax in enumerate(ax_list[0][:len(axes)]):
            ax.fill_between(grid, mean[:, j] - 2 * std[:, j], mean[:, j] + 2 * std[:, j], color="#bbbbbb", label="±2σ")
            ax.plot(grid, mean[:, j], color="k", label="E[r | t]")
            for d in demos:
                t, f, _, _ = _series(d, axes)
                ax.plot(t, f[:, j], color="#d62728", lw=0.4, alpha=0.5)
            ax.set_title(f"{task}: force {_AXIS[axes[j]]}"), ax.set_xlabel("time (s)"), ax.set_ylabel("N")
        ax_list[0][0].legend(loc="best", fontsize=8)
    if extra:
        _selection_panel(fig.add_subplot(1, 3, 3) if surface else ax_list[0][-1], selection)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_reproduction(task: str, profile: dict, trials: list[tuple[dict, dict]], path: Path) -> None:
    """Fig. 6/7: force over the trial against the therapist's band — (b) unassisted,
    (c) assisted (the force the task received), (d) assistance magnitude; one row per axis."""
    plt = _plt()
    axes = list(profile["axes"])
    grid = np.asarray(profile["time_s"])
    mean, std = np.asarray(profile["mean_n"]), np.asarray(profile["std_n"])
    fig, ax_grid = plt.subplots(len(axes), 3, figsize=(13, 3.0 * len(axes)), squeeze=False)
    for j in range(len(axes)):
        for col in range(2):
            ax = ax_grid[j][col]
            ax.fill_between(grid, mean[:, j] - 2 * std[:, j], mean[:, j] + 2 * std[:, j], color="#cccccc",
                            label="therapist ±2σ")
            ax.plot(grid, mean[:, j], color="k", lw=1)
    for entry, samples in trials:
        if not samples or entry.get("impairment") is not None or entry.get("controller") == FIXED_GAIN_CONTROLLER:
            continue
        t, f, a, _ = _series(samples, axes)
        color = _COLORS.get(entry["person"], "#9467bd")
        label = entry["person"]
        for j in range(len(axes)):
            if entry["assist"]:
                ax_grid[j][1].plot(t, f[:, j] + a[:, j], color=color, lw=1, label=f"{label} + robot")
                ax_grid[j][1].plot(t, f[:, j], color=color, lw=0.6, ls=":")
            else:
                ax_grid[j][0].plot(t, f[:, j], color=color, lw=1, label=label)
        if entry["assist"]:
            ax_grid[0][2].plot(t, np.linalg.norm(a, axis=1), color=color, lw=1, label=label)
    for j in range(len(axes)):
        ax_grid[j][0].set_title(f"(b) unassisted — force {_AXIS[axes[j]]}")
        ax_grid[j][1].set_title(f"(c) assisted — force {_AXIS[axes[j]]} (dotted: patient alone)")
        for col in range(2):
            ax_grid[j][col].set_xlabel("time (s)"), ax_grid[j][col].set_ylabel("N")
            ax_grid[j][col].legend(fontsize=7, loc="best")
    ax_grid[0][2].set_title("(d) assistance magnitude ‖f_assist‖"), ax_grid[0][2].set_xlabel("time (s)")
    ax_grid[0][2].set_ylabel("N"), ax_grid[0][2].legend(fontsize=7)
    for j in range(1, len(axes)):
        ax_grid[j][2].axis("off")
    fig.suptitle(f"{task}: patients against the therapist's band")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_force_position(task: str, demos: list[dict], trials: list[tuple[dict, dict]], axes: list[int], path: Path) -> None:
    """Force against position on each task axis: therapist demonstrations vs patients."""
    plt = _plt()
    fig, ax_list = plt.subplots(1, len(axes), figsize=(4.6 * len(axes), 3.8), squeeze=False)
    for j, ax in enumerate(ax_list[0]):
        for d in demos:
            _, f, _, x = _series(d, axes)
            ax.plot(x[:, j] * 100, f[:, j], color="#bbbbbb", lw=1)
        for entry, samples in trials:
            if not samples or entry.get("impairment") is not None or entry.get("controller") == FIXED_GAIN_CONTROLLER:
                continue
            _, f, a, x = _series(samples, axes)
            color = _COLORS.get(entry["person"], "#9467bd")
            ls = "-" if entry["assist"] else "--"
            total = f[:, j] + (a[:, j] if entry["assist"] else 0)
            ax.plot(x[:, j] * 100, total, color=color, ls=ls, lw=1,
                    label=f"{entry['person']} {'assisted' if entry['assist'] else 'unassisted'}")
        ax.set_xlabel(f"position {_AXIS[axes[j]]} (cm)"), ax.set_ylabel("force (N)")
        ax.set_title(f"{task}: force–position (grey: therapist)")
    ax_list[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(value, digits=2) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def summary_markdown(report: dict) -> str:
    """A clinician-readable summary of ``report.json``."""
    lines = ["# Assist-as-needed: the paper's two experiments", "",
             f"Run at {report.get('started_at', '')}, {report.get('variant', 'full')} variant, "
             f"{report.get('elapsed_s', 0):.0f} s.", ""]
    for task, body in report["tasks"].items():
        model = body.get("model", {})
        lines += [f"## {task}", "",
                  f"Model version `{str(model.get('version_id', ''))[:12]}`, K = {model.get('n_components')}, "
                  f"trained on {model.get('n_demonstrations')} demonstrations.", "",
                  "| person | assist | controller | completed | time (s) | force RMSE (N) | in band | patient alone in band | mean assist (N) | peak assist (N) | patient share | dropouts | watchdog trips |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for t in body["trials"]:
            lines.append("| " + " | ".join([
                t["person"] + (f" (impairment {t['impairment']:.2f})" if t.get("impairment") is not None else ""),
                _fmt(t["assist"]), t.get("controller") or "–", _fmt(t["completed"]), _fmt(t.get("completion_time_s"), 1),
                _fmt(t.get("force_rmse_n")), _fmt(t.get("in_band_fraction")), _fmt(t.get("patient_in_band_fraction")),
                _fmt(t.get("mean_assist_n")), _fmt(t.get("peak_assist_n")), _fmt(t.get("patient_share")),
                _fmt(t.get("assist_dropouts")), _fmt(t.get("watchdog_trips"))]) + " |")
        if body.get("impairment_sweep"):
            lines += ["", "Impairment sweep (assisted): " + ", ".join(
                f"{s['impairment']:.2f} → {_fmt(s['mean_assist_n'])} N, share {_fmt(s['patient_share'])}"
                + ("" if s["completed"] else " (not completed)") for s in body["impairment_sweep"])]
        lines += ["", "Claims:", ""]
        for name, claim in body.get("claims", {}).items():
            lines.append(f"- {name.replace('_', ' ')}: **{'holds' if claim['holds'] else 'does not hold'}**")
        lines += ["", *[f"![{f}]({f})" for f in body.get("figures", [])], ""]
    lines += ["Measures: *force RMSE* and *in band* compare the force the task received (patient plus "
              "robot) with the therapist's expected force E[r | t] and its ±2σ band; *patient alone* "
              "uses the patient's own force; *patient share* is Σ‖f_patient‖ / (Σ‖f_patient‖ + Σ‖f_assist‖).", ""]
    return "\n".join(lines)


def write_report(report: dict, out_dir: Path) -> dict[str, Path]:
    """Write report.json and summary.md into ``out_dir``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"report": out_dir / "report.json", "summary": out_dir / "summary.md"}
    paths["report"].write_text(json.dumps(report, indent=2, default=float))
    paths["summary"].write_text(summary_markdown(report))
    return paths
