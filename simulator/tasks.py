"""The two rehabilitation tasks of the paper as impedances the robot renders (pure Python).

No MuJoCo here: the gateway renders the same objects on a real HD2. A task turns the device
state into the force the robot must apply each cycle (``render``), says which device axes it uses
(``axes``), where a trial starts, and judges a finished trial (``evaluate``). Off-axis motion is
held by stiff rendered constraints, so a 1-DOF task stays 1-DOF on a 3-axis device.

Each task's name, axes and time limit are the task catalogue's (:mod:`wire.tasks`), which every
service reads; what is here is the physics. Numbers are scaled to the HD2 stand-in's force range (20 N per axis, assumed) and to hands
modelled by ~200 N/m spring arrays (see ``simulator.people``); none is given in the paper, so
every default below is *assumed* and chosen so that the therapist completes each task with
margin and the paper's patients do not (see simulator/README.md for the measured margins).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from simulator.errors import UnknownNameError
from wire.tasks import TASKS as CATALOGUE

__all__ = ["Task", "TrialMetrics", "DoorTask", "CakeTask", "DoorCompletion", "CakeCompletion", "TASKS",
           "make_task"]


@dataclass(frozen=True)
class TrialMetrics:
    """Per-trial result. ``score`` in [0, 1] is task progress (1 = done), for comparisons."""

    completed: bool
    completion_time_s: float | None
    score: float
    peak_force_n: float
    path_error_m: float
    details: dict = field(default_factory=dict)


class Task:
    """Interface of a rendered task; subclasses are frozen dataclasses of parameters."""

    name: str = ""
    axes: tuple[int, ...] = ()
    start_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_limit_s: float = 0.0

    def render(self, position_m, velocity_m_s, time_s: float) -> np.ndarray:
        """(3,) task impedance force the robot applies, N, from position (3,) m, velocity (3,) m/s."""
        raise NotImplementedError

    def evaluate(self, time_s, position_m, force_n) -> TrialMetrics:
        """Metrics of a trial from time (n,) s, position (n, 3) m and hand force (n, 3) N."""
        raise NotImplementedError

    def direction(self, position_m) -> np.ndarray:
        """(3,) unit vector along which progress is made at ``position_m`` (for simple assists)."""
        raise NotImplementedError

    def completion(self):
        """A fresh tracker of whether a trial is completed yet, fed its samples as they come
        (``update(time_s, position_m) -> bool``): the verdict of ``evaluate(...).completed``
        over the samples so far, at a cost per new sample, not per sample so far."""
        raise NotImplementedError


def _floats(vector) -> list[float]:
    """A (3,) array or sequence as Python floats (scalar maths on them is ~10× cheaper)."""
    if type(vector) is list:  # the gateway's stand-in reads lists of floats already
        return vector
    return vector.tolist() if isinstance(vector, np.ndarray) else [float(v) for v in vector]


def _first_time(time_s: np.ndarray, mask: np.ndarray) -> float | None:
    hits = np.flatnonzero(mask)
    return float(time_s[hits[0]] - time_s[0]) if hits.size else None


@dataclass(frozen=True)
class DoorTask(Task):
    """Self-closing door on the device's x axis (1-DOF: p = q = 1). All values assumed.

    Along x (opening > 0) the robot renders a closer: ``−preload − k·x − b·ẋ``; the preload is
    the minimum force needed to start opening (a latched, pre-tensioned closer). The closed stop at
    x = 0 is a stiff spring-damper for x < 0, so when released the door swings shut and rests
    against its stop (at x = −preload/k_stop, under a millimetre). y and z are held on the
    door's line by a stiff constraint. Success: opening ≥ ``target_opening_m`` within
    ``time_limit_s``.
    """

    name: str = CATALOGUE["door"].name
    axes: tuple[int, ...] = CATALOGUE["door"].axes
    start_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_limit_s: float = CATALOGUE["door"].time_limit_s
    preload_n: float = 4.0                # minimum opening force
    closer_stiffness_n_m: float = 40.0    # +4 N at the 0.10 m target
    closer_damping_n_s_m: float = 20.0
    target_opening_m: float = 0.10        # handle travel counted as "open"
    stop_stiffness_n_m: float = 5000.0
    stop_damping_n_s_m: float = 100.0     # ζ ≈ 0.6 on the 1.3 kg moving mass: no bouncing
    constraint_stiffness_n_m: float = 2000.0
    constraint_damping_n_s_m: float = 40.0

    def render(self, position_m, velocity_m_s, time_s: float) -> np.ndarray:
        x, y, z = _floats(position_m)
        vx, vy, vz = _floats(velocity_m_s)
        fx = -self.preload_n - self.closer_stiffness_n_m * x - self.closer_damping_n_s_m * vx
        if x < 0.0:
            fx -= self.stop_stiffness_n_m * x + self.stop_damping_n_s_m * vx
        kc, bc = self.constraint_stiffness_n_m, self.constraint_damping_n_s_m
        return np.array([fx, -kc * y - bc * vy, -kc * z - bc * vz])

    def direction(self, position_m) -> np.ndarray:
        return np.array([1.0, 0.0, 0.0])

    def completion(self) -> "DoorCompletion":
        return DoorCompletion(self)

    def evaluate(self, time_s, position_m, force_n) -> TrialMetrics:
        t = np.asarray(time_s, dtype=float)
        pos = np.asarray(position_m, dtype=float)
        f = np.asarray(force_n, dtype=float)
        in_time = (t - t[0]) <= self.time_limit_s + 1e-9
        opened = (pos[:, 0] >= self.target_opening_m) & in_time
        done_at = _first_time(t, opened)
        max_open = float(np.max(pos[in_time, 0]))
        return TrialMetrics(
            completed=done_at is not None,
            completion_time_s=done_at,
            score=1.0 if done_at is not None else min(0.99, max(0.0, max_open / self.target_opening_m)),
            peak_force_n=float(np.max(np.abs(f[:, 0]))),
            path_error_m=float(np.max(np.hypot(pos[:, 1], pos[:, 2]))),
            details={"max_opening_m": max_open, "final_opening_m": float(pos[-1, 0])},
        )


@dataclass(frozen=True)
class CakeTask(Task):
    """Cake cutting on all three axes (the paper's 2-DOF: z, then the x-y plane; p = q = 3).

    The knife starts at the origin; the cake's top is at ``surface_height_m`` (1 cm below). Below the surface (depth d > 0) the robot renders an
    upward resistance ``crust·min(d/crust_depth, 1) + k_z·d − b_z·ż`` (a crust that must be broken,
    then elastic resistance growing with depth) and, in x-y, viscous cutting resistance
    ``−b_cut·v_xy``. A plate stops the knife at ``plate_depth_m``. The cut follows an arc of
    ``arc_radius_m`` about the centre ``start − (R, 0)``, counter-clockwise from angle 0
    (moving +y first) to ``arc_angle_rad``. Success within ``time_limit_s``: the knife is at
    depth ≥ target − tol, has turned ≥ arc angle − tol, and while cutting has stayed within
    ``path_tolerance_m`` of the arc. All values assumed.
    """

    name: str = CATALOGUE["cake"].name
    axes: tuple[int, ...] = CATALOGUE["cake"].axes
    start_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_limit_s: float = CATALOGUE["cake"].time_limit_s
    surface_height_m: float = -0.01        # knife starts 1 cm above the cake
    crust_force_n: float = 2.0
    crust_depth_m: float = 0.002
    depth_stiffness_n_m: float = 100.0
    depth_damping_n_s_m: float = 30.0
    plate_depth_m: float = 0.05
    plate_stiffness_n_m: float = 5000.0
    target_depth_m: float = 0.02
    depth_tolerance_m: float = 0.003
    cutting_damping_n_s_m: float = 40.0
    arc_radius_m: float = 0.06
    arc_angle_rad: float = math.pi / 2
    angle_tolerance_rad: float = 0.10
    path_tolerance_m: float = 0.012

    @property
    def arc_center_m(self) -> tuple[float, float]:
        """(x, y) of the arc's centre, m."""
        return (self.start_position_m[0] - self.arc_radius_m, self.start_position_m[1])

    def render(self, position_m, velocity_m_s, time_s: float) -> np.ndarray:
        depth = self.surface_height_m - float(position_m[2])
        if depth <= 0.0:
            return np.zeros(3)
        vx, vy, vz = _floats(velocity_m_s)
        fz = (self.crust_force_n * min(depth / self.crust_depth_m, 1.0)
              + self.depth_stiffness_n_m * depth - self.depth_damping_n_s_m * vz)
        if depth > self.plate_depth_m:
            fz += self.plate_stiffness_n_m * (depth - self.plate_depth_m)
        b = self.cutting_damping_n_s_m
        return np.array([-b * vx, -b * vy, fz])

    def arc_point_m(self, angle_rad: float) -> np.ndarray:
        """(2,) x-y point of the arc at ``angle_rad``."""
        cx, cy = self.arc_center_m
        return np.array([cx + self.arc_radius_m * math.cos(angle_rad), cy + self.arc_radius_m * math.sin(angle_rad)])

    def direction(self, position_m) -> np.ndarray:
        depth = self.surface_height_m - position_m[2]
        if depth < self.target_depth_m - self.depth_tolerance_m:
            return np.array([0.0, 0.0, -1.0])
        cx, cy = self.arc_center_m
        angle = math.atan2(position_m[1] - cy, position_m[0] - cx)
        return np.array([-math.sin(angle), math.cos(angle), 0.0])

    def completion(self) -> "CakeCompletion":
        return CakeCompletion(self)

    def evaluate(self, time_s, position_m, force_n) -> TrialMetrics:
        t = np.asarray(time_s, dtype=float)
        pos = np.asarray(position_m, dtype=float)
        f = np.asarray(force_n, dtype=float)
        in_time = (t - t[0]) <= self.time_limit_s + 1e-9
        depth = self.surface_height_m - pos[:, 2]
        cx, cy = self.arc_center_m
        angle = np.arctan2(pos[:, 1] - cy, pos[:, 0] - cx)
        radial_error = np.abs(np.hypot(pos[:, 0] - cx, pos[:, 1] - cy) - self.arc_radius_m)
        cutting = depth >= self.target_depth_m - self.depth_tolerance_m
        # Radial error counts from where the knife is at depth until the end of the trial.
        started = np.flatnonzero(cutting)
        path_error = float(np.max(radial_error[started[0]:])) if started.size else 0.0
        running_error = np.zeros_like(radial_error)
        if started.size:
            running_error[started[0]:] = np.maximum.accumulate(radial_error[started[0]:])
        done = (cutting & in_time & (angle >= self.arc_angle_rad - self.angle_tolerance_rad)
                & (running_error <= self.path_tolerance_m))
        done_at = _first_time(t, done)
        max_depth = float(np.max(depth[in_time]))
        turned = float(np.max(np.where(cutting & in_time, angle, 0.0)))
        # Score: 1 when completed; otherwise half for depth, half for the arc (discounted by the
        # path error beyond tolerance), capped below 1 so a failure never ties a success.
        depth_part = float(np.clip(max_depth / (self.target_depth_m - self.depth_tolerance_m), 0.0, 1.0))
        arc_part = float(np.clip(turned / (self.arc_angle_rad - self.angle_tolerance_rad), 0.0, 1.0))
        path_factor = min(1.0, self.path_tolerance_m / path_error) if path_error > 0 else 1.0
        score = 1.0 if done_at is not None else min(0.99, 0.5 * depth_part + 0.5 * arc_part * path_factor)
        return TrialMetrics(
            completed=done_at is not None,
            completion_time_s=done_at,
            score=score,
            peak_force_n=float(np.max(np.linalg.norm(f, axis=1))),
            path_error_m=path_error,
            details={"max_depth_m": max_depth, "arc_turned_rad": turned,
                     "final_depth_m": float(depth[-1])},
        )


class _Completion:
    """What both trackers share: ``update`` takes the trial's next samples, time (n,) s and
    position (n, 3) m, in order, and returns whether the task is completed by them or earlier;
    a subclass's ``_done(elapsed_s, position_m)`` judges a chunk, ``elapsed_s`` counted from the
    trial's first sample (as ``evaluate`` counts from ``time_s[0]``)."""

    def __init__(self, task) -> None:
        self._task = task
        self._t0: float | None = None
        self.completed = False

    def update(self, time_s, position_m) -> bool:
        t = np.asarray(time_s, dtype=float)
        if self.completed or t.size == 0:
            return self.completed
        if self._t0 is None:
            self._t0 = float(t[0])
        self.completed = self._done(t - self._t0, np.asarray(position_m, dtype=float))
        return self.completed

    def _done(self, elapsed_s: np.ndarray, position_m: np.ndarray) -> bool:
        raise NotImplementedError


class DoorCompletion(_Completion):
    """Is a door trial completed yet? The verdict of ``DoorTask.evaluate(...).completed`` over
    the samples so far: opened to the target within the time limit."""

    def _done(self, elapsed_s: np.ndarray, position_m: np.ndarray) -> bool:
        k = self._task
        in_time = elapsed_s <= k.time_limit_s + 1e-9
        return bool(np.any((position_m[:, 0] >= k.target_opening_m) & in_time))


class CakeCompletion(_Completion):
    """Is a cake trial completed yet? The verdict of ``CakeTask.evaluate(...).completed`` over
    the samples so far; what it needs of the samples before (whether the knife has reached
    depth, the largest path error since) is carried."""

    def __init__(self, task: CakeTask) -> None:
        super().__init__(task)
        self._cutting_started = False
        self._max_path_error_m = 0.0

    def _done(self, elapsed_s: np.ndarray, position_m: np.ndarray) -> bool:
        k, pos = self._task, position_m
        cutting = (k.surface_height_m - pos[:, 2]) >= k.target_depth_m - k.depth_tolerance_m
        first = 0
        if not self._cutting_started:
            hits = np.flatnonzero(cutting)
            if not hits.size:
                return False
            first, self._cutting_started = int(hits[0]), True
        cx, cy = k.arc_center_m
        x, y = pos[first:, 0] - cx, pos[first:, 1] - cy
        radial_error = np.abs(np.hypot(x, y) - k.arc_radius_m)
        running_error = np.maximum.accumulate(np.maximum(radial_error, self._max_path_error_m))
        self._max_path_error_m = float(running_error[-1])
        done = (cutting[first:] & (elapsed_s[first:] <= k.time_limit_s + 1e-9)
                & (np.arctan2(y, x) >= k.arc_angle_rad - k.angle_tolerance_rad)
                & (running_error <= k.path_tolerance_m))  # fmt: skip
        return bool(np.any(done))


TASKS: dict[str, type[Task]] = {"door": DoorTask, "cake": CakeTask}  # every catalogue task's physics


def make_task(name: str | Task, **params) -> Task:
    """A task by registry name ("door", "cake") with optional parameter overrides."""
    if isinstance(name, Task):
        return name
    try:
        cls = TASKS[name]
    except KeyError:
        raise UnknownNameError(f"unknown task {name!r}; known: {sorted(TASKS)}") from None
    return cls(**params)
