"""The path channel (assist.path_channel) and its hook in the assist cycle, on synthetic paths."""

import math
from dataclasses import replace

import numpy as np
import pytest

from assist.adaptive_pid import CLOCK_BAND, PROGRESS_BAND, TIME_BAND, AdaptivePidSettings
from assist.controller import AssistController, PreparedModel
from assist.path_channel import ChannelShape, PathChannel, channel_force, device_path

ISO = [[1e-6, 0.0], [0.0, 1e-6]]  # σ = 1 mm on both axes
MOVING_X = [0.05, 0.0]  # the therapist's path runs along x at 50 mm/s


def force(error, velocity=MOVING_X, cov=ISO, sigmas=2.0, min_width=0.0, k=200.0, limit=3.0):
    return channel_force(error, velocity, cov, sigmas, min_width, k, limit)


def test_no_help_inside_the_channel_and_a_push_back_beyond_its_wall():
    assert force([0.0, 0.0019]) == [0.0, 0.0]  # 1.9 mm across: inside the 2σ = 2 mm wall
    assert force([0.0, 0.002]) == [0.0, 0.0]
    beyond = force([0.0, 0.003])  # 1 mm beyond the wall
    assert beyond[0] == pytest.approx(0.0, abs=1e-12)
    assert beyond[1] == pytest.approx(-3.0 * math.tanh(200.0 * 0.001 / 3.0))  # toward the path
    assert force([0.0, -0.003])[1] == pytest.approx(-beyond[1])


def test_smooth_at_the_wall_and_saturating_far_out():
    just = force([0.0, 0.002 + 1e-6])[1]
    assert just == pytest.approx(-200.0 * 1e-6, rel=1e-3)  # no step: slope K_s from zero
    assert force([0.0, 1.0])[1] == pytest.approx(-3.0)
    assert all(abs(force([0.0, d])[1]) <= 3.0 for d in np.linspace(0, 0.5, 50))


def test_only_the_error_across_a_moving_path_counts():
    # 30 mm behind along the path, 1 mm across: the channel leaves the lag to the law's timing
    assert force([-0.03, 0.001]) == [0.0, 0.0]
    along_only = force([-0.03, 0.0])
    assert np.abs(along_only).max() < 1e-3  # the residual of the rest-speed fade only
    # where the therapist rests the whole error counts
    assert force([-0.03, 0.0], velocity=[0.0, 0.0])[0] == pytest.approx(3.0 * math.tanh(200.0 * 0.028 / 3.0))


def test_the_width_is_the_spread_in_the_errors_direction_with_a_floor():
    wide_y = [[1e-6, 0.0], [0.0, 25e-6]]  # σ_y = 5 mm
    assert force([0.0, 0.009], cov=wide_y) == [0.0, 0.0]  # inside 2σ_y = 10 mm
    assert force([0.0, 0.009], cov=ISO)[1] < 0.0
    assert force([0.0, 0.004], cov=ISO, min_width=0.005) == [0.0, 0.0]


def test_the_device_path_is_recovered_from_the_hand_path_by_eq_2():
    gamma, psi = np.diag([200.0, 150.0]), np.diag([10.0, 8.0])
    t = np.linspace(0.0, 3.0, 301)
    # a device path from rest (g² with g = 1 − cos ωt: no speed nor acceleration at 0), its eq. 2
    # hand path and a force, all known exactly
    x, v, a = [], [], []
    for amp, w in ((0.05, 2.0), (0.02, 1.5)):
        g, dg, ddg = 1 - np.cos(w * t), w * np.sin(w * t), w * w * np.cos(w * t)
        x.append(amp * g * g), v.append(2 * amp * g * dg), a.append(2 * amp * (dg * dg + g * ddg))
    x, v, a = (np.stack(c, axis=1) for c in (x, v, a))
    f = np.stack([2.0 + np.sin(t), -1.0 + 0.5 * t], axis=1)
    h = x + (a + v @ psi.T + f) @ np.linalg.inv(gamma).T
    xs, vs = device_path(t, h, f, gamma, psi, substeps=20)
    assert np.abs(xs - x).max() < 5e-4  # within 0.5 mm, where h − x is up to 12 mm
    assert np.abs(h - x).max() > 0.01
    assert np.abs(vs - v).max() < 5e-3


def circle_channel(shape):
    """A path round a 60 mm circle at 1 rad/s, σ 1 mm, the shape given."""
    t = np.linspace(0.0, 3.0, 301)
    r = 0.06
    x = np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
    v = np.stack([-r * np.sin(t), r * np.cos(t)], axis=1)
    cov = np.broadcast_to(np.array(ISO), (t.size, 2, 2))
    return PathChannel(t, x, v, cov, shape)


def test_the_channel_measures_the_distance_to_the_path_whatever_the_reference_moment():
    channel = circle_channel(ChannelShape(2.0, 0.0, 200.0, 3.0))
    # 4 mm outside the circle at angle 1.0 rad, compared at moments 0.15 s apart (the reference
    # time's jumps): the force is the same, radial, 2 mm beyond the wall
    position = [0.064 * math.cos(1.0), 0.064 * math.sin(1.0)]
    expected = 3.0 * math.tanh(200.0 * 0.002 / 3.0)
    for t in (0.9, 1.0, 1.05):
        fx, fy = channel.force(t, position)
        assert math.hypot(fx, fy) == pytest.approx(expected, rel=0.02)
        assert fx * math.cos(1.0) + fy * math.sin(1.0) < 0.0  # inward, toward the path
    assert channel.force(1.0, [0.061 * math.cos(1.0), 0.061 * math.sin(1.0)]) == [0.0, 0.0]


class LinePathModel:
    """A one-component mixture over [r (2), h (2), t]: the therapist's hand moves along x at
    20 mm/s pressing 1 N along x; small positional spread. Mixture arrays as ImpedanceModel's."""

    p_, q_ = 2, 2
    time_range_s_ = (0.0, 5.0)

    def __init__(self):
        self.weights_ = np.array([1.0])
        mean = np.array([1.0, 0.0, 0.05, 0.0, 2.5])
        cov = np.diag([0.04, 0.04, 1e-6, 1e-6, 25.0 / 12.0])
        cov[2, 4] = cov[4, 2] = 0.02 * cov[4, 4]  # h_x = 0.05 + 0.02 (t − 2.5)
        cov[2, 2] += 0.02 ** 2 * cov[4, 4]
        self.means_, self.covariances_ = mean[None], cov[None]

    def predict(self, h, t):
        return np.array([1.0, 0.0]), np.diag([0.04, 0.04])


def run_cycle(settings, position, cycles=1):
    ctl = AssistController(settings)
    ctl.set_model(PreparedModel(LinePathModel(), axes=(0, 1), stiffness_n_m=200.0, damping_n_s_m=10.0))
    ctl.start_trial(1, True)
    out = None
    for k in range(cycles):  # at the same spot, the force the therapist's, the last command applied
        out = ctl.step(1, 2.3 + k * 1e-3, position, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0],
                       out.force_n if out else None)  # fmt: skip
    return out.force_n


def test_every_named_law_leaves_the_channel_off():
    for law in (AdaptivePidSettings(), CLOCK_BAND, TIME_BAND, PROGRESS_BAND):
        assert law.path_channel_sigmas == 0.0


def test_the_controller_adds_the_channels_push_toward_the_path():
    # the therapist's device path at t: h̄ − Γ⁻¹f̄ along x, y = 0; the device 15 mm off it in y
    on_path = [0.05 + 0.02 * (2.3 - 2.5) - 1.0 / 200.0, 0.0, 0.0]
    off_path = [on_path[0], 0.015, 0.0]
    off = run_cycle(CLOCK_BAND, off_path)
    assert off == pytest.approx(run_cycle(CLOCK_BAND, on_path))  # without the channel, blind to position
    channel = replace(CLOCK_BAND, path_channel_sigmas=2.0, path_channel_min_m=0.005, path_stiffness_n_m=200.0)
    pushed = run_cycle(channel, off_path)
    assert pushed[1] - off[1] == pytest.approx(-3.0 * math.tanh(200.0 * 0.010 / 3.0), rel=0.01)
    assert pushed[0] == pytest.approx(off[0], abs=1e-3) and pushed[2] == 0.0
    assert run_cycle(channel, on_path) == pytest.approx(run_cycle(CLOCK_BAND, on_path), abs=1e-9)
    # the law sees the push in the assist the device applied: where the total leaves the force
    # band the cooperative integral takes part of it back, not all of it
    held = run_cycle(channel, off_path, cycles=300)[1] - run_cycle(CLOCK_BAND, off_path, cycles=300)[1]
    assert -1.75 < held < -0.3
    # the fixed law never has it
    fixed = replace(channel, adaptive=False)
    assert run_cycle(fixed, off_path) == pytest.approx(run_cycle(replace(CLOCK_BAND, adaptive=False), off_path))


def test_settings_reject_a_negative_channel():
    with pytest.raises(ValueError):
        AdaptivePidSettings(path_channel_sigmas=-1.0)
    with pytest.raises(ValueError):
        AdaptivePidSettings(path_stiffness_n_m=math.nan)


def test_the_force_has_no_step_where_the_path_slows_to_its_end():
    # a 60 mm arc that slows to rest (angle 1.6·(1 − e^{−2t})), σ 1 mm, a stiff wall at 2 mm; the
    # device 9 mm inside the arc and behind; the reference time creeps and jumps 0.3 s (the
    # progress clock's search; the device stays within the search window of it): the channel's
    # force moves smoothly with it
    t = np.linspace(0.0, 3.0, 301)
    angle, rate = 1.6 * (1 - np.exp(-2 * t)), 3.2 * np.exp(-2 * t)
    r = 0.06
    x = np.stack([r * np.cos(angle), r * np.sin(angle)], axis=1)
    v = np.stack([-r * np.sin(angle) * rate, r * np.cos(angle) * rate], axis=1)
    channel = PathChannel(t, x, v, np.broadcast_to(np.array(ISO), (t.size, 2, 2)), ChannelShape(2.0, 0.0, 2000.0, 3.0))
    forces = []
    for k in range(400):
        a = 1.44 + 0.0001 * k  # the device creeps along near the arc's slow end, 9 mm inside it
        position = [(r - 0.009) * math.cos(a), (r - 0.009) * math.sin(a)]
        reference = 1.25 + 0.0005 * k - (0.3 if (k // 50) % 2 else 0.0)  # the device within the search window
        forces.append(channel.force(reference, position))
    forces = np.array(forces)
    assert np.abs(forces).max() > 2.0  # it pushes (7 mm beyond the wall)
    assert np.linalg.norm(np.diff(forces, axis=0), axis=1).max() < 0.05
