"""Trials on the simulated HD2: the behaviour the paper's experiments need, measured on physics."""

import numpy as np
import pytest

from learner.demonstration import Demonstration
from learner.interaction import hand_position
from simulator.device import DeviceReading, SimulatedHD2
from simulator.episode import (
    generate_demonstrations,
    measure_realtime_factor,
    nominal_force_profile,
    run_paced,
    run_trial,
)
from simulator.people import make_person
from simulator.tasks import make_task

TASKS = ("door", "cake")


@pytest.fixture(scope="module")
def device():
    return SimulatedHD2()


@pytest.fixture(scope="module")
def profiles():
    return {name: nominal_force_profile(name) for name in TASKS}


def _p_assist(task, profile, gain=1.0):
    """assist = k·(therapist's nominal force − measured force) on the task's axes."""
    mask = np.zeros(3)
    mask[list(task.axes)] = 1.0

    def assist(reading: DeviceReading, t: float) -> np.ndarray:
        i = min(int(round(t * 1000.0)), len(profile) - 1)
        return gain * (profile[i] - reading.force_n) * mask

    return assist


def test_door_closes_by_itself_when_released(device):
    door = make_task("door")
    record = run_trial(door, None, seed=0, duration_s=3.0, device=device, start_position_m=(0.08, 0.0, 0.0))
    x = record.position_m[:, 0]
    assert x[0] == pytest.approx(0.08)
    assert np.all(x[-500:] < 0.001)              # shut and resting on its stop
    assert np.min(x) > -0.002                    # the stop holds (−preload/k_stop ≈ −0.8 mm)
    assert not record.metrics.completed


@pytest.mark.parametrize("task_name,seed", [("door", 0), ("cake", 0), ("cake", 7)])
def test_therapist_completes_each_task(task_name, seed, device):
    record = run_trial(task_name, "therapist", seed=seed, device=device)
    m = record.metrics
    assert m.completed and m.score == 1.0
    assert m.completion_time_s < make_task(task_name).time_limit_s
    assert m.peak_force_n < 12.0  # well inside the 20 N device limit
    assert np.max(np.abs(record.applied_force_n)) < 20.0


@pytest.mark.parametrize("task_name", TASKS)
@pytest.mark.parametrize("name", ["patient-1", "patient-2"])
def test_patient_presets_fail_unaided(task_name, name, device):
    m = run_trial(task_name, name, seed=1, device=device).metrics
    assert not m.completed and m.score < 0.95


@pytest.mark.parametrize("task_name", TASKS)
@pytest.mark.parametrize("name", ["patient-1", "patient-2"])
def test_more_impairment_never_gives_a_better_unaided_result(task_name, name, device):
    task = make_task(task_name)
    # The door's pull ends at 12 s; by 13 s every opening has settled (the score is the maximum).
    duration = 13.0 if task_name == "door" else None
    scores = [run_trial(task, make_person(name, task, impairment=level), seed=2, device=device,
                        duration_s=duration).metrics.score
              for level in (0.0, 0.25, 0.5, 0.75, 1.0)]
    assert scores[0] == 1.0 and scores[-1] < 0.5
    assert all(later <= earlier + 1e-12 for earlier, later in zip(scores, scores[1:])), scores


def test_fatigue_lowers_the_result(device):
    fresh = run_trial("door", make_person("healthy", "door"), seed=2, device=device).metrics
    tired = run_trial("door", make_person("healthy", "door", fatigue_rate_per_s=0.1), seed=2, device=device).metrics
    assert fresh.completed and not tired.completed and tired.score < fresh.score


@pytest.mark.parametrize("task_name", TASKS)
@pytest.mark.parametrize("name", ["patient-1", "patient-2"])
def test_proportional_assist_on_force_shortfall_lets_patients_complete(task_name, name, device, profiles):
    task = make_task(task_name)
    record = run_trial(task, name, seed=3, assist=_p_assist(task, profiles[task_name]), device=device)
    assert record.metrics.completed
    peak_assist = np.max(np.abs(record.assist_force_n))
    assert 0.5 < peak_assist < 6.0  # a few newtons, far inside the 20 N limit
    assert np.max(np.abs(record.applied_force_n)) < 15.0


def test_constant_assist_along_the_door_lets_patient_1_open_it(device):
    door = make_task("door")
    record = run_trial(door, "patient-1", seed=3, device=device,
                       assist=lambda reading, t: 3.0 * door.direction(reading.position_m))
    assert record.metrics.completed


@pytest.mark.parametrize("task_name", TASKS)
def test_same_seed_same_trajectory_bit_for_bit(task_name):
    a = run_trial(task_name, "therapist", seed=11, duration_s=2.0)
    b = run_trial(task_name, "therapist", seed=11, duration_s=2.0, device=SimulatedHD2())
    c = run_trial(task_name, "therapist", seed=12, duration_s=2.0)
    for name in ("time_s", "position_m", "velocity_m_s", "acceleration_m_s2", "force_n", "true_hand_position_m"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.force_n, c.force_n)


@pytest.mark.parametrize("task_name", TASKS)
@pytest.mark.parametrize("name", ["therapist", "patient-1"])
def test_eq2_with_the_true_coupling_recovers_the_hand_exactly(task_name, name, device):
    person = make_person(name, task_name)
    record = run_trial(task_name, person, seed=4, device=device, duration_s=4.0)  # exact at every sample
    hand = person.trial(4)
    est = hand_position(record.position_m, record.velocity_m_s, record.acceleration_m_s2, record.force_n,
                        hand.stiffness_n_m, hand.damping_n_s_m)
    assert np.max(np.abs(est - record.true_hand_position_m)) < 1e-9


@pytest.mark.parametrize("task_name,bound_m", [("door", 0.5e-3), ("cake", 1.5e-3)])
@pytest.mark.parametrize("seed", [0, 3])
def test_eq2_with_nominal_damping_is_within_the_stated_bound(task_name, bound_m, seed, device):
    """Nominal Ψ vs the therapist's randomised damper: error = Γ⁻¹ (Ψ − Ψ_nom) ȧ exactly."""
    therapist = make_person("therapist", task_name)
    # The door's hand is fastest mid-pull (6 s): 8 s covers the peak speed the bound depends on.
    duration = 8.0 if task_name == "door" else None
    record = run_trial(task_name, therapist, seed=seed, device=device, duration_s=duration)
    demo = record.to_demonstration(rate_hz=1000.0)
    error = np.abs(demo.hand_position_m - demo.true_hand_position_m)
    d_psi = abs(therapist.trial(seed).damping_n_s_m[0, 0] - 10.0)
    speed = np.abs(demo.velocity_m_s)
    np.testing.assert_allclose(error, d_psi * speed / 200.0, atol=1e-9)
    assert np.max(error) <= bound_m


def test_to_demonstration_restricts_to_task_axes_at_100_hz(device):
    door = run_trial("door", "therapist", seed=0, device=device).to_demonstration()
    assert isinstance(door, Demonstration)
    assert door.n_samples == 1600 and door.p == door.q == 1
    assert np.allclose(np.diff(door.time_s), 0.01)
    assert door.meta["axes"] == [0] and door.meta["completed"] is True
    cake = run_trial("cake", "patient-2", seed=0, device=device).to_demonstration()
    assert cake.n_samples == 600 and cake.p == cake.q == 3
    np.testing.assert_allclose(cake.stiffness_n_m, [200.0, 200.0, 200.0], atol=1e-9)  # nominal Γ, not the patient's
    assert cake.joint_samples().shape == (600, 7)


def test_generate_demonstrations_is_the_paper_set_and_reproducible():
    demos = generate_demonstrations("cake", n_trials=3, seed=5)
    again = generate_demonstrations("cake", n_trials=3, seed=5)
    assert [d.n_samples for d in demos] == [600, 600, 600]
    assert len({d.trial_id for d in demos}) == 3
    assert all(d.meta["completed"] for d in demos)
    for a, b in zip(demos, again):
        assert np.array_equal(a.force_n, b.force_n)
    assert not np.array_equal(demos[0].force_n, demos[1].force_n)  # the damper varies per trial


def test_device_reading_is_a_consistent_copy(device):
    task = make_task("door")
    device.reset(task, make_person("therapist", task), seed=0)
    for _ in range(200):
        device.apply_force(task.render(device.read().position_m, device.read().velocity_m_s, 0.0))
        device.step()
    r = device.read()
    assert r.time_s == pytest.approx(0.2)
    for v in (r.position_m, r.velocity_m_s, r.acceleration_m_s2, r.force_n, r.applied_force_n, r.true_hand_position_m):
        assert v.shape == (3,) and v.dtype == float
    r.position_m[:] = 9.0
    assert device.read().position_m[0] != 9.0
    with pytest.raises(AttributeError):
        r.time_s = 1.0  # frozen


class _FakeClock:
    """A wall clock that advances only when slept on (or by a fixed cost per reading)."""

    def __init__(self, cost_s: float) -> None:
        self.now, self.cost_s, self.sleeps = 0.0, cost_s, []

    def __call__(self) -> float:
        self.now += self.cost_s
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


def test_paced_run_waits_for_absolute_deadlines():
    clock = _FakeClock(cost_s=0.0002)
    record, stats = run_paced("door", "therapist", seed=0, duration_s=0.05, clock=clock, sleep=clock.sleep)
    assert stats.steps == 50 and record.time_s.size == 50
    assert stats.overruns == 0
    # absolute deadlines: the total wall time is the simulated time, not 50 × (period + cost)
    assert stats.wall_s == pytest.approx(0.05, abs=0.001)
    slow = _FakeClock(cost_s=0.0015)  # each cycle costs 1.5 ms of a 1 ms period
    _, late = run_paced("door", "therapist", seed=0, duration_s=0.02, clock=slow, sleep=slow.sleep)
    assert late.overruns == 20 and late.realtime_factor < 1.0


def test_paced_run_on_the_real_clock_gives_the_offline_trajectory():
    paced, stats = run_paced("cake", "therapist", seed=0, duration_s=0.05, speed=1.0)
    offline = run_trial("cake", "therapist", seed=0, duration_s=0.05)
    assert stats.steps == 50
    assert np.array_equal(paced.position_m, offline.position_m)  # one code path


def test_realtime_factor_is_measured():
    factor = measure_realtime_factor(0.05)
    assert np.isfinite(factor) and factor > 0.0
