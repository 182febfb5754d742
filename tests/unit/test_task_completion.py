"""A task's completion tracker, fed a trial's samples chunk by chunk, gives the verdict of
``evaluate(...).completed`` over the samples so far at every chunk (pure: no MuJoCo)."""

import math

import numpy as np
import pytest

from simulator.tasks import CakeTask, DoorTask


def _door_trials(rng):
    door, n = DoorTask(), 1200
    for end_m, span_s in ((0.12, 16.0), (0.12, 40.0), (0.09, 16.0), (0.2, 8.0)):
        t = np.linspace(0.0, span_s, n)
        pos = np.zeros((n, 3))
        pos[:, 0] = end_m * t / span_s + rng.normal(0.0, 0.004, n)  # noise crosses the target
        pos[:, 1:] = rng.normal(0.0, 0.002, (n, 2))
        yield door, t, pos


def _cake_trials(rng):
    cake, n = CakeTask(), 1200
    cx, cy = cake.arc_center_m
    cases = ((0.02, math.pi / 2, 0.0, 5.0), (0.01, math.pi / 2, 0.0, 5.0),  # done; too shallow
             (0.02, 0.8, 0.0, 5.0), (0.02, math.pi / 2, 0.02, 5.0),  # too short; off the path
             (0.02, math.pi / 2, 0.0, 12.0), (0.02, math.pi / 2, 0.006, 5.0))  # too late; noisy
    for depth, turn, wobble_m, span_s in cases:
        t = np.linspace(0.0, span_s, n)
        lowering = np.minimum(1.0, t / (0.3 * span_s))  # down first, then the arc
        angle = turn * np.clip((t - 0.3 * span_s) / (0.6 * span_s), 0.0, 1.0)
        radius = cake.arc_radius_m + wobble_m * np.sin(7.0 * angle) + rng.normal(0.0, 0.001, n)
        pos = np.column_stack([cx + radius * np.cos(angle), cy + radius * np.sin(angle),
                               cake.surface_height_m * lowering - depth * lowering])
        yield cake, t, pos


@pytest.mark.parametrize("chunk", [3, 100, 5000])
@pytest.mark.parametrize("trials", [_door_trials, _cake_trials])
def test_completion_in_chunks_agrees_with_evaluate_over_the_samples_so_far(trials, chunk):
    verdicts = []
    for task, t, pos in trials(np.random.default_rng(3)):
        tracker = task.completion()
        for end in range(chunk, t.size + chunk, chunk):
            start, end = end - chunk, min(end, t.size)
            expected = task.evaluate(t[:end], pos[:end], np.zeros_like(pos[:end])).completed
            assert tracker.update(t[start:end], pos[start:end]) == expected, (task.name, end)
        verdicts.append(expected)
    assert True in verdicts and False in verdicts  # both outcomes were exercised


def test_a_completed_trial_stays_completed_and_an_empty_chunk_changes_nothing():
    door = DoorTask()
    tracker = door.completion()
    assert not tracker.update(np.array([]), np.zeros((0, 3)))
    assert tracker.update(np.array([0.0, 1.0]), np.array([[0.0, 0, 0], [0.11, 0, 0]]))
    assert tracker.update(np.array([2.0]), np.array([[0.0, 0, 0]]))  # closed again: still done
