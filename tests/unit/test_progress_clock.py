"""The band law's tolerance in time (issue 14): E[h | t] from the same mixture, and the clock
that follows a patient's progress along it, never more than its lag behind the clock."""

import numpy as np
import pytest

from learner.time_reference import ProgressClock, TimeReference, TimeTable
from tests.unit.test_time_reference import brute_force, random_mixture


@pytest.mark.parametrize("seed", range(3))
def test_the_hand_path_is_the_mixture_of_the_hand_dimensions_conditioned_on_time(seed):
    rng = np.random.default_rng(seed)
    w, means, covs = random_mixture(rng, p=2, q=2)

    class Model:  # what from_model reads of a fitted ImpedanceModel
        weights_, means_, covariances_, p_, time_range_s_ = w, means, covs, 2, (-5.0, 5.0)

    hand = TimeReference.from_model(Model, "hand")
    order = [2, 3, 0, 1, 4]  # h first, then r, then t
    for t in (-1.0, 0.0, 0.7):
        mean, cov = hand.predict_one(t)
        bm, bc = brute_force(w, means[:, order], covs[:, order][:, :, order], 2, t)
        np.testing.assert_allclose(mean, bm, atol=1e-10)
        np.testing.assert_allclose(cov, bc, atol=1e-10)
    with pytest.raises(ValueError, match="outputs"):
        TimeReference.from_model(Model, "velocity")


class _Path:
    """A TimeTable-shaped straight path: the hand at ``speed``·t along x, rows every 10 ms."""

    def __init__(self, speed=0.01, duration_s=10.0, step_s=0.01):
        n = int(round(duration_s / step_s)) + 1
        self.t0, self.inv_step, self.last = 0.0, 1.0 / step_s, n - 1
        self.mean = [[speed * i * step_s] for i in range(n)]
        self.std = [[0.0] for _ in range(n)]


def _follow(clock, hand_at, until_s=8.0, dt=1e-3):
    """Reference times for a hand moving as ``hand_at(t)``, one sample a ms."""
    return [(t, clock.time(t, [hand_at(t)])) for t in np.arange(0.0, until_s, dt)]


def test_on_schedule_the_reference_is_the_clock():
    clock = ProgressClock(_Path(), lag_s=0.5)
    for t, at in _follow(clock, lambda t: 0.01 * t):
        assert t - 0.011 <= at <= t  # the progress is searched on the path's 10 ms rows


def test_a_little_behind_the_patient_is_compared_with_where_they_are():
    clock = ProgressClock(_Path(), lag_s=0.5)
    for t, at in _follow(clock, lambda t: 0.01 * max(t - 0.3, 0.0)):
        if t > 1.0:
            assert at == pytest.approx(t - 0.3, abs=0.011)


def test_far_behind_the_reference_is_never_more_than_the_lag_behind_the_clock():
    clock = ProgressClock(_Path(), lag_s=0.5)
    stalled = _follow(clock, lambda t: 0.01 * min(t, 2.0))  # stops at 2 s: weakness stays visible
    assert all(t - 0.5 - 1e-9 <= at <= t for t, at in stalled)
    assert [at for t, at in stalled if t > 3.0] == pytest.approx([t - 0.5 for t, _ in stalled if t > 3.0])


def test_lateness_is_the_lag_as_a_fraction_of_the_tolerance_one_when_held_up():
    # what the band law's recentring of a patient held up reads (assist.adaptive_pid)
    def lateness(hand_at, t_end):
        clock = ProgressClock(_Path(), lag_s=0.5)
        _follow(clock, hand_at, t_end)
        return clock.lateness

    assert lateness(lambda t: 0.01 * t, 4.0) == 0.0  # on schedule
    assert lateness(lambda t: 0.01 * max(t - 0.2, 0.0), 4.0) == pytest.approx(0.4, abs=0.03)
    assert lateness(lambda t: 0.01 * min(t, 2.0), 4.0) == 1.0  # stalled: pinned at the tolerance
    assert ProgressClock(_Path(), lag_s=0.0).lateness == 0.0


def test_ahead_of_the_therapist_the_reference_is_the_clock_and_progress_never_goes_back():
    clock = ProgressClock(_Path(), lag_s=0.5)
    ahead = _follow(clock, lambda t: 0.01 * (t + 1.0))
    assert all(at == t for t, at in ahead)
    before = clock.progress_s
    clock.time(8.0, [0.0])  # the hand jumps back to the start: progress stays
    assert clock.progress_s >= before - 1e-12


def test_zero_lag_is_the_clock_itself_and_reset_starts_over():
    assert [at for t, at in _follow(ProgressClock(_Path(), 0.0), lambda t: 0.0, 2.0)] == \
        [t for t, _ in _follow(ProgressClock(_Path(), 0.0), lambda t: 0.0, 2.0)]
    clock = ProgressClock(_Path(), lag_s=0.5)
    _follow(clock, lambda t: 0.01 * t, 3.0)
    clock.reset()
    assert clock.progress_s == 0.0
    clock.reset(progress_s=2.0)  # a new model mid-trial keeps the patient's progress
    assert clock.progress_s == pytest.approx(2.0)
    with pytest.raises(ValueError, match="lag_s"):
        ProgressClock(_Path(), -0.1)


def test_works_on_a_tabulated_model_path():
    from learner import ImpedanceModel
    from learner.synthetic import door_demonstrations

    model = ImpedanceModel(n_components=3, random_state=0).fit(door_demonstrations(seed=0))
    path = TimeTable(TimeReference.from_model(model, "hand"), step_s=0.01)
    clock = ProgressClock(path, lag_s=0.5)
    mean_at = lambda t: path.lookup(t)[0][0]  # noqa: E731  the therapist's own mean hand
    assert all(t - 0.011 <= at <= t for t, at in _follow(clock, mean_at, 6.0) if t > 0.5)


def test_only_the_band_law_reads_the_reference_at_the_patients_progress():
    """The fixed-gain baseline, the printed law and the clock-only band law compare with the clock;
    the band law with a width in time (TIME_BAND, 0.3 s; PROGRESS_BAND, 0.5 s) with a moment at
    most its lag tolerance behind it (a
    stalled patient: exactly that)."""
    from assist.adaptive_pid import CLOCK_BAND, PROGRESS_BAND, TIME_BAND, AdaptivePidSettings
    from assist.controller import AssistController, PreparedModel
    from learner import ImpedanceModel
    from learner.synthetic import door_demonstrations

    model = ImpedanceModel(n_components=3, random_state=0).fit(door_demonstrations(seed=0))
    prepared = PreparedModel(model, (0,), 200.0, 10.0)
    clock_mean = lambda t: prepared.reference([0.0], t, True)[0][0]  # noqa: E731
    for settings, lag in ((AdaptivePidSettings(adaptive=False), 0.0), (AdaptivePidSettings(coupling="gains"), 0.0),
                          (PROGRESS_BAND, 0.5), (CLOCK_BAND, 0.0), (TIME_BAND, 0.3),
                          (AdaptivePidSettings(), 0.0)):
        ctl = AssistController(settings)
        ctl.set_model(prepared)
        ctl.start_trial(1, True)
        for k in range(4000):  # the hand never moves: from 0.5 s on, the reference is 0.5 s late
            t = k * 1e-3
            out = ctl.step(1, t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert out.expected_force_n[0] == pytest.approx(clock_mean(t - lag), abs=1e-9), settings


def test_the_vertical_axis_can_have_a_width_in_time_of_its_own():
    """With ``vertical_lag_tolerance_s`` the z axis's reference is read by a clock of its own (a
    patient stalled at the start of the lowering: exactly that long behind), the other axes' at ``lag_tolerance_s``; off (0),
    in TIME_BAND, for the fixed gains and on a model without a vertical axis, every axis is read
    at the one clock."""
    from dataclasses import replace

    from assist.adaptive_pid import TIME_BAND, AdaptivePidSettings
    from assist.controller import AssistController, PreparedModel
    from learner import ImpedanceModel
    from learner.synthetic import cake_demonstrations, door_demonstrations

    cake = PreparedModel(ImpedanceModel(n_components=3, random_state=0).fit(cake_demonstrations(n_trials=4, seed=0)),
                         (0, 2), 400.0, 10.0)  # fmt: skip
    door = PreparedModel(ImpedanceModel(n_components=3, random_state=0).fit(door_demonstrations(seed=0)),
                         (0,), 200.0, 10.0)  # fmt: skip

    def stalled(settings, prepared, until_s=2.0):  # still lowering: the path runs away from the start
        ctl = AssistController(settings)
        ctl.set_model(prepared)
        ctl.start_trial(1, True)
        zero = (0.0, 0.0, 0.0)
        for k in range(int(until_s * 1000)):
            out = ctl.step(1, k * 1e-3, zero, zero, zero, zero)
        return k * 1e-3, out

    def at(prepared, t):
        return prepared.reference([0.0] * len(prepared.axes), t, True)

    own = replace(TIME_BAND, vertical_lag_tolerance_s=0.8)
    t, out = stalled(own, cake)
    assert out.expected_force_n[0] == pytest.approx(at(cake, t - 0.3)[0][0], abs=1e-9)  # x: the main clock
    assert out.expected_force_n[1] == pytest.approx(at(cake, t - 0.8)[0][1], abs=1e-9)  # z: its own
    assert out.sigma_n[1] == pytest.approx(at(cake, t - 0.8)[1][1], abs=1e-9)
    assert at(cake, t - 0.8)[0][1] != pytest.approx(at(cake, t - 0.3)[0][1], abs=1e-3)  # the test can tell them apart
    for settings, lag in ((TIME_BAND, 0.3), (replace(own, adaptive=False), 0.0)):
        t, out = stalled(settings, cake)
        assert out.expected_force_n == pytest.approx(at(cake, t - lag)[0], abs=1e-9), settings
    t, out = stalled(own, door)
    assert out.expected_force_n[0] == pytest.approx(at(door, t - 0.3)[0][0], abs=1e-9)
    with pytest.raises(ValueError, match="vertical_lag_tolerance_s"):
        AdaptivePidSettings(vertical_lag_tolerance_s=-0.1)
