"""The assistance law (eq. 10–12) and the assist cycle, on synthetic inputs."""

import math
from dataclasses import replace

import numpy as np
import pytest

from assist.adaptive_pid import AdaptivePid, AdaptivePidSettings, PidGains
from assist.controller import AssistController, AssistFlag, PreparedModel

DT = 1e-3


def make_pid(**kw) -> AdaptivePid:
    return AdaptivePid(AdaptivePidSettings(**kw), p=1)


def test_gain_is_below_base_inside_band_base_at_edge_above_outside():
    pid = make_pid(band_sigmas=2.0)
    sigma = np.array([1.5])
    inside = pid.gains(np.array([0.5]), sigma)[0, 0]
    edge = pid.gains(np.array([3.0]), sigma)[0, 0]
    outside = pid.gains(np.array([5.0]), sigma)[0, 0]
    k0 = pid.settings.gains.k0
    assert inside < k0
    assert edge == pytest.approx(k0)
    assert outside > k0


def test_gains_are_clamped_to_zero_and_max():
    g = PidGains(k0=1.0, k_slope=10.0, k_max=2.0)
    pid = AdaptivePid(AdaptivePidSettings(gains=g), p=2)
    gains = pid.gains(np.array([0.0, 100.0]), np.array([5.0, 0.1]))
    assert gains[0, 0] == 0.0
    assert gains[0, 1] == 2.0
    assert np.all(gains >= 0)


def test_fixed_gain_mode_ignores_spread():
    pid = make_pid(adaptive=False)
    a = pid.gains(np.array([0.1]), np.array([10.0]))
    b = pid.gains(np.array([9.0]), np.array([0.01]))
    np.testing.assert_array_equal(a, b)
    assert a[0, 0] == pid.settings.gains.k0


def test_variance_form_uses_the_literal_variance():
    pid = AdaptivePid(AdaptivePidSettings(coupling="gains", form="variance"), p=1)
    # spread is a variance here: |e| equal to it gives exactly K0.
    assert pid.gains(np.array([4.0]), np.array([4.0]))[0, 0] == pytest.approx(1.0)


def test_proportional_response_sign_and_saturation():
    pid = make_pid(adaptive=False, force_limit_n=5.0)
    out = pid.step(np.array([3.0]), np.array([1.0]), np.array([1.0]), DT)
    assert out.force_n[0] > 0  # patient short of the therapist: push in the therapist's direction
    big = pid.step(np.array([300.0]), np.array([0.0]), np.array([1.0]), DT)
    assert big.force_n[0] == pytest.approx(5.0)
    assert big.saturated


def test_integral_anti_windup_recovers_quickly():
    settings = AdaptivePidSettings(gains=PidGains(k0=0.0, k_slope=0.0, i0=50.0, i_max=50.0, i_slope=0.0, d0=0.0, d_slope=0.0), force_limit_n=5.0, integral_limit_n=4.0)
    pid = AdaptivePid(settings, p=1)
    for _ in range(5000):  # 5 s of a large persistent error
        out = pid.step(np.array([20.0]), np.array([0.0]), np.array([1.0]), DT)
    assert out.force_n[0] <= 5.0
    assert abs(pid._integral[0]) <= 4.0 + 1e-9
    # Error reverses: without anti-windup the output would stay positive for seconds.
    steps = 0
    while pid.step(np.array([0.0]), np.array([20.0]), np.array([1.0]), DT).force_n[0] > 0:
        steps += 1
        assert steps < 200
    assert steps < 200


def test_derivative_is_filtered_against_sensor_noise():
    rng = np.random.default_rng(0)
    settings = AdaptivePidSettings(gains=PidGains(k0=0.0, k_slope=0.0, i0=0.0, i_slope=0.0, d0=0.02, d_max=0.02, d_slope=0.0), force_limit_n=100.0)
    pid = AdaptivePid(settings, p=1)
    raw = []
    for _ in range(2000):
        noise = rng.normal(0, 0.05, 1)
        raw.append(pid.step(np.array([1.0]), noise, np.array([1.0]), DT).force_n[0])
    unfiltered_std = 0.02 * 0.05 * math.sqrt(2) / DT
    assert np.std(raw[100:]) < 0.3 * unfiltered_std


def test_settings_are_validated():
    with pytest.raises(ValueError, match="form"):
        AdaptivePidSettings(form="sigma2")
    with pytest.raises(ValueError, match="coupling"):
        AdaptivePidSettings(coupling="mahalanobis")
    with pytest.raises(ValueError, match="band coupling"):
        AdaptivePidSettings(form="variance")  # the band is measured in σ
    with pytest.raises(ValueError, match="leak_per_s"):
        AdaptivePidSettings(leak_per_s=-1.0)
    with pytest.raises(ValueError, match="k0"):
        PidGains(k0=float("nan"))
    with pytest.raises(ValueError, match="exceeds"):
        PidGains(k0=5.0, k_max=1.0)


class ConstantModel:
    """A test double: the therapist always pushes `mean` with spread `sigma` on one axis."""

    p_ = 1
    q_ = 1

    def __init__(self, mean=4.0, sigma=0.5):
        self.mean, self.sigma = mean, sigma

    def predict(self, h, t):
        return np.array([self.mean]), np.array([[self.sigma**2]])


def vec(x=0.0):
    return np.array([x, 0.0, 0.0])


def controller_with_model(**model_kw) -> AssistController:
    ctl = AssistController()
    ctl.set_model(PreparedModel(ConstantModel(**model_kw), axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0))
    return ctl


def test_controller_commands_zero_without_model_or_trial():
    ctl = AssistController()
    out = ctl.step(1, 0.0, vec(), vec(), vec(), vec())
    assert out.flags & AssistFlag.NO_MODEL and not any(out.force_n)
    ctl = controller_with_model()
    out = ctl.step(0, 0.0, vec(), vec(), vec(), vec())
    assert out.flags & AssistFlag.NO_SESSION and not any(out.force_n)
    ctl.start_trial(3, assist_enabled=False)
    out = ctl.step(3, 0.0, vec(), vec(), vec(), vec())
    assert out.flags & AssistFlag.ASSIST_DISABLED and not any(out.force_n)


def test_controller_rejects_nan_input_with_flag():
    ctl = controller_with_model()
    ctl.start_trial(1, True)
    out = ctl.step(1, 0.01, vec(), vec(), vec(), np.array([np.nan, 0, 0]))
    assert out.flags & AssistFlag.BAD_INPUT
    assert out.force_n == (0.0, 0.0, 0.0)


def test_controller_assists_on_the_task_axis_only():
    ctl = controller_with_model(mean=4.0)
    ctl.start_trial(1, True)
    out = None
    for k in range(200):
        out = ctl.step(1, k * DT, vec(0.01), vec(), vec(), vec(1.0))
    assert out.force_n[0] > 0
    assert out.force_n[1] == 0 and out.force_n[2] == 0
    assert out.error_n[0] == pytest.approx(3.0)


def test_assistance_small_inside_band_large_outside():
    inside = controller_with_model(mean=4.0, sigma=1.0)
    outside = controller_with_model(mean=4.0, sigma=1.0)
    for c in (inside, outside):
        c.start_trial(1, True)
    for k in range(300):
        a = inside.step(1, k * DT, vec(), vec(), vec(), vec(3.5)).force_n[0]   # |e| = 0.5 < 2σ
        b = outside.step(1, k * DT, vec(), vec(), vec(), vec(0.0)).force_n[0]  # |e| = 4 > 2σ
    assert b > 10 * a


def test_model_with_wrong_axes_is_refused():
    with pytest.raises(ValueError, match="axes"):
        PreparedModel(ConstantModel(), axes=(0, 1), stiffness_n_m=200.0, damping_n_s_m=5.0)


def test_trial_performance_measures():
    from assist.performance import TrialPerformance

    perf = TrialPerformance(band_sigmas=2.0)
    for k in range(100):
        inside = k < 75
        perf.add([3.0 if inside else 0.0], [1.0 if not inside else 0.0], [3.5], [0.5])
    s = perf.summary()
    # Patient alone: 75 samples 0.5 N short (inside 2σ = 1 N), 25 samples 3.5 N short.
    assert s["patient_in_band_fraction"] == pytest.approx(0.75)
    assert s["patient_force_rmse_n"] == pytest.approx(math.sqrt((75 * 0.25 + 25 * 12.25) / 100))
    # With the robot's 1 N counted, the last 25 are 2.5 N short: still outside the band.
    assert s["in_band_fraction"] == pytest.approx(0.75)
    assert s["force_rmse_n"] == pytest.approx(math.sqrt((75 * 0.25 + 25 * 6.25) / 100))
    assert s["mean_assist_n"] == pytest.approx(0.25)
    assert s["peak_assist_n"] == pytest.approx(1.0)
    assert s["patient_share"] == pytest.approx(225 / (225 + 25))
    empty = TrialPerformance().summary()
    assert empty["patient_share"] == 1.0 and empty["force_rmse_n"] is None


@pytest.mark.parametrize("coupling", ["band", "gains"])
def test_cooperative_error_converges_to_the_shortfall(coupling):
    # The patient pushes 1 N of the therapist's 4 N; whatever the robot adds counts toward the 4 N.
    # Far outside the band, the band law too gives the whole shortfall: at once up to the band's
    # edge, the rest as its slow integral takes over from the leaking fast one (~5 s here).
    ctl = AssistController(AdaptivePidSettings(coupling=coupling))
    ctl.set_model(PreparedModel(ConstantModel(mean=4.0, sigma=0.2), axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0))
    ctl.start_trial(1, True)
    applied = (0.0, 0.0, 0.0)
    for k in range(8000):
        out = ctl.step(1, k * DT, vec(), vec(), vec(), vec(1.0), applied)
        applied = out.force_n
    assert applied[0] == pytest.approx(3.0, abs=0.05)
    assert out.error_n[0] == pytest.approx(3.0)  # reported error is the patient's own shortfall


def test_patient_error_form_is_the_literal_eq_11():
    from assist.controller import AssistLaw

    ctl = AssistController(law=AssistLaw(error="patient"))
    ctl.set_model(PreparedModel(ConstantModel(mean=4.0), axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0))
    ctl.start_trial(1, True)
    forces = [ctl.step(1, k * DT, vec(), vec(), vec(), vec(1.0), vec(9.0)).force_n[0] for k in range(2000)]
    # The applied assist is ignored: the integral keeps growing toward saturation on a constant error.
    assert forces[-1] > forces[100] > 0


def test_assist_law_is_validated():
    from assist.controller import AssistLaw

    with pytest.raises(ValueError, match="reference"):
        AssistLaw(reference="position")
    with pytest.raises(ValueError, match="error"):
        AssistLaw(error="total")


# -- the band coupling (issue 14) and the printed law kept beside it ----------------------------
def run_pid(settings, patient_force, mean=4.0, sigma=0.5, seconds=3.0, p_force=None):
    """Cooperative loop on one axis: the assist applied is the one computed the sample before.
    ``patient_force(t)`` is the patient's own force; returns (times, assists) as arrays."""
    pid = AdaptivePid(settings, p=1)
    own, times, out = 0.0, [], []
    for n in range(int(seconds / DT)):
        t = n * DT
        own = pid.step([mean], [patient_force(t)], [sigma], DT, [own]).force_n[0]
        times.append(t), out.append(own)
    return np.asarray(times), np.asarray(out)


BAND = AdaptivePidSettings()
FIXED = AdaptivePidSettings(adaptive=False)


def test_band_law_leaks_its_help_away_once_the_patient_is_inside_the_band():
    # 1 s far short (1 N of the therapist's 4 N), then the patient alone is 0.5 N short: inside
    # the ±2σ = ±1 N band. The band law hands the help back; the fixed law keeps closing to 4 N.
    def patient(t):
        return 1.0 if t < 1.0 else 3.5

    t, band = run_pid(BAND, patient)
    _, fixed = run_pid(FIXED, patient)
    assert band[t < 1.0].max() > 2.0  # it did help while the patient was far outside
    late = t > 2.5
    assert np.abs(band[late]).max() < 0.05
    assert fixed[late].mean() == pytest.approx(0.5, abs=0.05)


def test_band_law_adds_nothing_for_a_patient_inside_the_band_from_the_start():
    _, band = run_pid(BAND, lambda t: 3.4)  # 0.6 N short of 4 N, band ±1 N
    _, fixed = run_pid(FIXED, lambda t: 3.4)
    assert np.abs(band).max() < 1e-9
    assert fixed[-1] == pytest.approx(0.6, abs=0.02)


def test_band_law_is_firm_outside_the_band():
    # 3 N short with a ±1 N band: at once the band law gives at least what fixed gains give (its
    # gains are above K0 while the task is outside the band), and at rest the whole shortfall.
    t, band = run_pid(BAND, lambda t: 1.0, seconds=4.0)
    _, fixed = run_pid(FIXED, lambda t: 1.0, seconds=4.0)
    assert band[0] >= fixed[0] > 1.0
    assert band[-1] == pytest.approx(3.0, abs=0.05) and fixed[-1] == pytest.approx(3.0, abs=0.05)


def test_band_law_is_continuous_across_the_band_edge():
    # The patient's force ramps slowly out through the band's edge and back: no jump.
    t, band = run_pid(BAND, lambda t: 3.5 - 2.0 * min(t, 3.0 - t), seconds=3.0)
    assert band.max() > 1.0
    assert np.abs(np.diff(band)).max() < 0.02


def test_band_gains_are_scheduled_on_the_normalised_squared_error():
    pid = make_pid()
    g, sigma = pid.settings.gains, np.array([0.5])  # band half-width 1 N
    centre, edge, out = (pid.gains(np.array([e]), sigma)[:, 0] for e in (0.0, 1.0, 2.0))
    assert centre[0] == pytest.approx(g.k0 - g.k_slope)  # ρ = 0
    assert edge[0] == pytest.approx(g.k0)  # ρ = 1
    assert out[0] == pytest.approx(g.k0 + 3 * g.k_slope)  # ρ = 4


def _drive(settings, cooperative):
    """The pre-issue-14 regression input: two axes, moving targets, spreads and forces."""
    pid = AdaptivePid(settings, p=2)
    out, own = [], [0.0, 0.0]
    for n in range(1500):
        t = n * 1e-3
        mean = [3.0 + math.sin(2 * t), -1.0 + 0.5 * math.cos(3 * t)]
        force = [1.0 + 0.8 * math.sin(5 * t), -0.2 * math.sin(t)]
        sd = [0.2 + 0.1 * math.sin(t), 0.3]
        spread = sd if settings.form == "sigma" else [v * v for v in sd]
        own = list(pid.step(mean, force, spread, 1e-3, own if cooperative else None).force_n)
        out.append(own)
    return [out[i] for i in (10, 500, 1499)]


# Outputs of assist/adaptive_pid.py as of commit 32d8e23 (before the band coupling) on _drive.
_PRINTED = {
    ("sigma", True): [(1.292722932831, -0.248476089105), (2.035155615204, -0.65790596316),
                      (1.86494950733, -0.986415538866)],
    ("sigma", False): [(3.698105984291, -0.493662699115), (11.092439531568, -2.253184998327),
                       (9.936405452841, -8.338853564923)],
    ("variance", True): [(1.335554359567, -0.278114150167), (2.067150250122, -0.692099216872),
                         (1.813348112141, -0.982824070564)],
    ("variance", False): [(4.071757692093, -0.626293546446), (12.0, -2.791512397586),
                          (10.289538063143, -9.274244560959)],
}
_FIXED = [(1.013264553716, -0.255004649686), (1.792096744754, -0.641939116595),
          (1.929310501, -0.981539183704)]


@pytest.mark.parametrize("form, cooperative", list(_PRINTED))
def test_printed_law_is_unchanged_when_selected(form, cooperative):
    got = _drive(AdaptivePidSettings(coupling="gains", form=form), cooperative)
    np.testing.assert_allclose(got, _PRINTED[(form, cooperative)], rtol=0, atol=1e-9)


@pytest.mark.parametrize("coupling", ["band", "gains"])
def test_fixed_gain_baseline_is_unchanged_whatever_the_coupling(coupling):
    got = _drive(AdaptivePidSettings(adaptive=False, coupling=coupling), True)
    np.testing.assert_allclose(got, _FIXED, rtol=0, atol=1e-9)


# -- the band law's recentring for a patient held up (issue 14, late_recentre_per_s) --------------
def run_held_up(settings, lateness, patient=3.4, seconds=3.0):
    """The cooperative loop on one axis with the reference's lateness held at ``lateness``."""
    pid = AdaptivePid(settings, p=1)
    own, out = 0.0, []
    for _ in range(int(seconds / DT)):
        own = pid.step([4.0], [patient], [0.5], DT, [own], lateness).force_n[0]
        out.append(own)
    return np.asarray(out)


HELD_UP = AdaptivePidSettings(lag_tolerance_s=0.3, late_recentre_per_s=0.5)


def test_a_patient_held_up_inside_the_band_is_recentred_slowly():
    # 0.6 N short of 4 N, inside the ±1 N band: on schedule nothing is added (the band law);
    # pinned at the lag tolerance (lateness 1) the help grows, at the slow rate, toward the
    # shortfall — the K = 2 door of a live full demo, where a patient inside the band stalled.
    assert np.abs(run_held_up(HELD_UP, lateness=0.0)).max() < 1e-9
    assert np.abs(run_held_up(HELD_UP, lateness=0.99)).max() < 1e-9  # late, within the tolerance
    held = run_held_up(HELD_UP, lateness=1.0, seconds=8.0)
    assert held[int(0.5 / DT)] < 0.3  # slow: 0.5/s, not the fast integral's I0
    assert held[-1] == pytest.approx(0.6, abs=0.05)
    assert np.abs(np.diff(held)).max() < 0.01  # no step
    # off (0, the default) or without a tolerance in time: the band law as before
    off = replace(HELD_UP, late_recentre_per_s=0.0)
    assert np.abs(run_held_up(off, lateness=1.0)).max() < 1e-9
    assert np.abs(run_held_up(replace(HELD_UP, lag_tolerance_s=0.0), lateness=1.0)).max() < 1e-9


def test_a_patient_held_up_for_long_has_the_band_close_over_the_closing_time():
    # the completion safeguard (held_up_closing_s): 0.6 N short inside the ±1 N band, held up
    # (lateness 1), the dead zone narrows to nothing over 1 s, and the law then closes the
    # shortfall as it would outside the band; without it (0, the default) nothing is added
    closing = AdaptivePidSettings(lag_tolerance_s=0.3, held_up_closing_s=1.0)
    assert np.abs(run_held_up(replace(closing, held_up_closing_s=0.0), lateness=1.0)).max() < 1e-9
    assert np.abs(run_held_up(closing, lateness=0.99)).max() < 1e-9  # late, within the tolerance
    held = run_held_up(closing, lateness=1.0, seconds=4.0)
    assert np.abs(held[:int(0.35 / DT)]).max() < 1e-9  # the zone still wider than the shortfall
    assert held[int(1.0 / DT)] > 0.1
    assert held[-1] == pytest.approx(0.6, abs=0.05)
    assert np.abs(np.diff(held)).max() < 0.01  # no step


def test_help_given_to_a_patient_held_up_is_forgotten_once_on_schedule():
    pid = AdaptivePid(HELD_UP, p=1)
    own = 0.0
    for n in range(int(6.0 / DT)):
        own = pid.step([4.0], [3.4], [0.5], DT, [own], 1.0 if n * DT < 4.0 else 0.0).force_n[0]
        if n * DT == pytest.approx(4.0, abs=DT / 2):
            assert own > 0.4
    assert abs(own) < 0.05
