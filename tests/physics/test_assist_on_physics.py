"""The assistance law closed around the MuJoCo door, offline (no network): the paper's claims
on physics, and why the printed law is not the default."""

import collections

import numpy as np
import pytest

from assist.adaptive_pid import AdaptivePidSettings
from assist.controller import AssistController, AssistLaw, PreparedModel
from assist.performance import TrialPerformance
from learner import ImpedanceModel
from simulator.episode import generate_demonstrations, run_trial
from simulator.people import NOMINAL_DAMPING_N_S_M, NOMINAL_STIFFNESS_N_M, make_person
from simulator.tasks import make_task


@pytest.fixture(scope="module")
def door():
    task = make_task("door")
    model = ImpedanceModel(random_state=0).fit(generate_demonstrations("door", n_trials=3, seed=0))
    return task, PreparedModel(model, task.axes, NOMINAL_STIFFNESS_N_M, NOMINAL_DAMPING_N_S_M)


_RESULTS: dict = {}


def trial(door, person, assist=True, law=None, settings=None):
    """One offline trial (cached: several tests read the same run)."""
    key = (person, assist, law, settings)
    if key not in _RESULTS:
        _RESULTS[key] = _run(door, person, assist, law, settings)
    return _RESULTS[key]


def _run(door, person, assist, law, settings):
    task, prepared = door
    ctl = AssistController(settings or AdaptivePidSettings(), law or AssistLaw())
    ctl.set_model(prepared)
    ctl.start_trial(1, assist)
    perf = TrialPerformance()
    applied = {"force": (0.0, 0.0, 0.0)}

    def assist_fn(reading, t):
        out = ctl.step(1, t, reading.position_m, reading.velocity_m_s, reading.acceleration_m_s2,
                       reading.force_n, applied["force"])
        perf.add(reading.force_n[:1], applied["force"][:1], out.expected_force_n, out.sigma_n)
        applied["force"] = out.force_n
        return np.array(out.force_n)

    record = run_trial(task, make_person(person, task), seed=11, assist=assist_fn, duration_s=task.time_limit_s)
    return record.metrics, perf.summary()


def test_patient_fails_unassisted_and_completes_with_just_enough_help(door):
    unaided, unaided_perf = trial(door, "patient-1", assist=False)
    helped, helped_perf = trial(door, "patient-1")
    assert not unaided.completed
    assert helped.completed
    # The task received the therapist's force (inside the band most of the time) ...
    assert helped_perf["in_band_fraction"] > 0.8 > unaided_perf["in_band_fraction"]
    # ... while the patient still did most of the work, with help well inside the device limit.
    assert helped_perf["patient_share"] > 0.5
    assert helped_perf["peak_assist_n"] < 8.0


def test_healthy_control_gets_little_assistance(door):
    _, healthy = trial(door, "healthy")
    _, patient = trial(door, "patient-2")
    assert healthy["mean_assist_n"] < 0.25 * patient["mean_assist_n"]
    assert healthy["patient_share"] > 0.9


PRINTED = AdaptivePidSettings(coupling="gains")  # eq. 12's gain schedule on the error to the mean


def test_printed_law_runs_away_on_a_compliant_hand(door):
    # eq. 10–11 as printed (PID on f_therapist − f_patient): the assistance unloads the hand,
    # which raises the error, which raises the assistance — it ends pinned at its limit.
    _, literal = trial(door, "patient-1", law=AssistLaw(error="patient"), settings=PRINTED)
    _, cooperative = trial(door, "patient-1")
    assert literal["peak_assist_n"] == pytest.approx(AdaptivePidSettings().force_limit_n)
    assert literal["patient_share"] < cooperative["patient_share"]


def _run_multirate(door, person, batch, delay_periods):
    """The assist as the multi-rate loop runs it: every sample through the controller, one
    command per ``batch`` samples, applied ``delay_periods`` stream periods later and held."""
    task, prepared = door
    ctl = AssistController(AdaptivePidSettings(), AssistLaw())
    ctl.set_model(prepared)
    ctl.start_trial(1, True)
    in_flight = collections.deque([(0.0, 0.0, 0.0)] * delay_periods)  # commands on their way
    k = [0]
    applied = {"force": (0.0, 0.0, 0.0)}
    trace = []

    def assist_fn(reading, t):
        out = ctl.step(1, t, reading.position_m, reading.velocity_m_s, reading.acceleration_m_s2,
                       reading.force_n, applied["force"])
        k[0] += 1
        if k[0] % batch == 0:  # a message goes out; its answer arrives delay_periods later
            in_flight.append(out.force_n)
            applied["force"] = in_flight.popleft()  # held by the gateway until the next one
        trace.append(applied["force"][0])
        return np.array(applied["force"])

    record = run_trial(task, make_person(person, task), seed=11, assist=assist_fn,
                       duration_s=task.time_limit_s)  # fmt: skip
    return record.metrics, np.asarray(trace)


@pytest.mark.parametrize("delay_periods", [1, 2, 3])
def test_the_law_completes_without_oscillation_with_stream_delay(door, delay_periods):
    """250 Hz stream (4 samples a message), the command 1–3 stream periods late: the patient
    still completes, and the assist is as smooth as the per-sample loop's (its total variation
    per second within 1.5× of the no-delay run's, no growing swing)."""
    base_metrics, base = _run_multirate(door, "patient-1", batch=1, delay_periods=1)
    metrics, trace = _run_multirate(door, "patient-1", batch=4, delay_periods=delay_periods)
    assert base_metrics.completed and metrics.completed
    variation, base_variation = np.abs(np.diff(trace)).sum(), np.abs(np.diff(base)).sum()
    assert variation <= 1.5 * base_variation, (variation, base_variation)
    assert np.abs(trace).max() <= np.abs(base).max() + 1.0
    half = len(trace) // 2  # an oscillation that grows would swing more in the second half
    swing = [np.abs(np.diff(part)).sum() / len(part) for part in (trace[:half], trace[half:])]
    assert swing[1] <= max(swing[0], 1e-3), swing
    print(f"\ndelay {delay_periods} x 4 ms: total variation {variation:.1f} N "
          f"(per-sample loop {base_variation:.1f} N), per-sample swing by half {swing}")


def _record(door, person, settings):
    """The 1 kHz record of one offline trial (not cached)."""
    task, prepared = door
    ctl = AssistController(settings, AssistLaw())
    ctl.set_model(prepared)
    ctl.start_trial(1, True)
    applied = {"force": (0.0, 0.0, 0.0)}

    def assist_fn(reading, t):
        out = ctl.step(1, t, reading.position_m, reading.velocity_m_s, reading.acceleration_m_s2,
                       reading.force_n, applied["force"])
        applied["force"] = out.force_n
        return np.array(out.force_n)

    return run_trial(task, make_person(person, task), seed=11, assist=assist_fn, duration_s=task.time_limit_s)


def _share_until_done(record) -> float:
    """Patient share up to completion, as a reproduction that ends on success reports it."""
    done = record.time_s <= record.time_s[0] + record.metrics.completion_time_s
    f = np.abs(record.force_n[done, 0]).sum()
    return float(f / (f + np.abs(record.assist_force_n[done, 0]).sum()))


@pytest.mark.parametrize("person", ["patient-1", "patient-2"])
def test_band_law_leaves_the_patient_more_of_the_work_than_fixed_gains(door, person):
    """Same person, seed and model, only the law differs (issue 14): both complete, and up to
    completion the band law leaves the patient at least 0.05 more of the work (the printed
    eq. 12 law is shown beside)."""
    band = _record(door, person, AdaptivePidSettings())
    fixed = _record(door, person, AdaptivePidSettings(adaptive=False))
    assert band.metrics.completed and fixed.metrics.completed
    shares = {name: _share_until_done(r) for name, r in (("band", band), ("fixed", fixed))}
    assert shares["band"] >= shares["fixed"] + 0.05, shares
    printed = _share_until_done(_record(door, person, PRINTED))
    print(f"\n{person}: patient share until done: band {shares['band']:.3f}, fixed {shares['fixed']:.3f}, "
          f"printed eq. 12 {printed:.3f}")
