"""Simulated therapists and patients: a hand plan plus the spring-damper array coupling it.

A person is what holds the handle: an intended hand trajectory ``a_h(t)`` (the hand plan) and
an arm that pulls the hand side toward it through a spring array Γ and slows it with a damper Ψ.
The force the person applies to the hand side (eq. 2's hand side, the 1 kg unit mass) is::

    F_h = c(t) · Γ (a_h(t) − a_r) − Ψ ȧ_r,     c(t) = exp(−fatigue_rate · t)

Γ is built from a spring array as in the paper's rig (Fig. 5): springs of stiffness k_i along unit
directions u_i give ``Γ = Σ w_i k_i u_i u_iᵀ`` (small-displacement stiffness; w_i ∈ [0, 1] is how
much of spring i is left). The therapist's array is symmetric about the task's lines of motion,
so Γ is diagonal (200 N/m on each axis). Patients have springs removed: Γ loses stiffness along
the line and gains off-diagonal (lateral) terms.

Impairment. Each patient preset has an order in which its springs are lost; ``impairment`` in
[0, 1] removes them continuously in that order (spring r of n is gone by impairment (r + 1)/n),
so 0 = the therapist's array, 1 = no springs left in the task plane (no useful force), and every
weight — hence the unaided result — is non-increasing in impairment. A preset is the point on its
path where exactly its springs are removed (door: patient-1 = 1/4, patient-2 = 2/4; cake:
patient-1 = 3/8 (lowering is weak), patient-2 = 2/8 (cutting is weak)).

Variability (seeded, per trial): the therapist's arm damper Ψ is drawn uniformly in
``Ψ_nominal·[1 − spread, 1 + spread]`` (the paper's randomised virtual damper) and the plan's
timing is stretched by a factor ~ N(1, jitter). Patients keep the nominal Ψ with smaller jitter.
Eq. 2's estimate always uses the *nominal therapist* Γ, Ψ (``nominal_stiffness_n_m``,
``nominal_damping_n_s_m``) — the paper's pre-selected matrices — whoever holds the handle.

Pure Python + NumPy; no MuJoCo here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from simulator.errors import UnknownNameError
from simulator.tasks import CakeTask, DoorTask, Task, make_task
from wire.tasks import HAND_DAMPING_N_S_M, HAND_STIFFNESS_N_M

__all__ = [
    "SpringArray", "DoorHandPlan", "CakeHandPlan", "HandTrial", "Person", "Therapist", "Patient",
    "PRESETS", "NOMINAL_STIFFNESS_N_M", "NOMINAL_DAMPING_N_S_M", "door_array", "cake_array",
    "make_person", "min_jerk",
]

# The simulated therapist is built to be eq. 2's nominal hand: its array's stiffness on each axis
# is Γ and its arm damper's mean is Ψ, the device's hand-model constants (wire.tasks).
NOMINAL_STIFFNESS_N_M = HAND_STIFFNESS_N_M
NOMINAL_DAMPING_N_S_M = HAND_DAMPING_N_S_M


def min_jerk(s: float) -> float:
    """Minimum-jerk progress 10s³ − 15s⁴ + 6s⁵ of s clipped to [0, 1]."""
    s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


@dataclass(frozen=True)
class SpringArray:
    """Springs ``stiffness_n_m`` (n,) along unit ``directions`` (n, 3), named for removal."""

    names: tuple[str, ...]
    stiffness_n_m: tuple[float, ...]
    directions: tuple[tuple[float, float, float], ...]

    def matrix(self, weights=None) -> np.ndarray:
        """(3, 3) Γ = Σ w_i k_i u_i u_iᵀ, N/m; ``weights`` (n,) default all 1."""
        u = np.asarray(self.directions, dtype=float)
        u = u / np.linalg.norm(u, axis=1, keepdims=True)
        k = np.asarray(self.stiffness_n_m, dtype=float)
        w = np.ones_like(k) if weights is None else np.asarray(weights, dtype=float)
        return np.einsum("i,ij,ik->jk", w * k, u, u)


def _planar(deg: float) -> tuple[float, float, float]:
    return (math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0)


def door_array(stiffness_n_m: float = NOMINAL_STIFFNESS_N_M) -> SpringArray:
    """Four x-y springs at ±30°, ±60° about the door's line (x) plus one z spring: Γ = k·I."""
    k = stiffness_n_m / 2.0  # cos²30 + cos²60 = 1 per side, two sides
    return SpringArray(
        names=("p30", "p60", "m30", "m60", "z"),
        stiffness_n_m=(k, k, k, k, stiffness_n_m),
        directions=(_planar(30), _planar(60), _planar(-30), _planar(-60), (0.0, 0.0, 1.0)),
    )


def cake_array(stiffness_n_m: float = NOMINAL_STIFFNESS_N_M, tilt_deg: float = 20.0) -> SpringArray:
    """Four x-y springs (±30°, ±60°) and four near-vertical springs tilted ``tilt_deg`` to ±x, ±y.

    Stiffnesses are solved so that Γ = k·I exactly.
    """
    s, c = math.sin(math.radians(tilt_deg)), math.cos(math.radians(tilt_deg))
    k_v = stiffness_n_m / (4.0 * c * c)
    k_p = (stiffness_n_m - 2.0 * k_v * s * s) / 2.0
    return SpringArray(
        names=("p30", "p60", "m30", "m60", "vx+", "vx-", "vy+", "vy-"),
        stiffness_n_m=(k_p, k_p, k_p, k_p, k_v, k_v, k_v, k_v),
        directions=(_planar(30), _planar(60), _planar(-30), _planar(-60),
                    (s, 0.0, c), (-s, 0.0, c), (0.0, s, c), (0.0, -s, c)),
    )


# Per task: preset -> (order in which springs are lost, number lost at the preset).
PRESETS: dict[str, dict[str, tuple[tuple[str, ...], int]]] = {
    "door": {
        "patient-1": (("p30", "m60", "p60", "m30"), 1),
        "patient-2": (("p30", "p60", "m30", "m60"), 2),
    },
    "cake": {
        "patient-1": (("vx+", "vy+", "vx-", "vy-", "p30", "p60", "m30", "m60"), 3),
        "patient-2": (("m30", "m60", "vx+", "vy+", "vx-", "vy-", "p30", "p60"), 2),
    },
}


@dataclass(frozen=True)
class DoorHandPlan:
    """Minimum-jerk pull of ``pull_m`` along +x over ``pull_s``, then hold (hand leads the door)."""

    start_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pull_m: float = 0.15
    pull_s: float = 12.0
    duration_s: float = 16.0

    def position_m(self, t: float) -> np.ndarray:
        """(3,) intended hand position at trial time ``t`` s."""
        return np.array(self.position_xyz(t))

    def position_xyz(self, t: float) -> tuple[float, float, float]:
        """``position_m`` as plain floats (the 1 kHz path)."""
        x0, y0, z0 = self.start_m
        return (x0 + self.pull_m * min_jerk(t / self.pull_s), y0, z0)

    def stretched(self, factor: float) -> "DoorHandPlan":
        """The same plan with its motion timing scaled by ``factor``."""
        return replace(self, pull_s=self.pull_s * factor)


@dataclass(frozen=True)
class CakeHandPlan:
    """Lower the hand to ``lower_to_z_m`` (min-jerk, ``lower_s``), then sweep the arc.

    The arc (centre ``center_m``, ``radius_m``) is swept from angle 0 to ``end_angle_rad``
    (beyond the task's arc: the hand leads the knife) over ``cut_s`` starting at ``cut_start_s``.
    """

    start_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lower_to_z_m: float = -0.06
    lower_s: float = 1.8
    center_m: tuple[float, float] = (-0.06, 0.0)
    radius_m: float = 0.06
    end_angle_rad: float = math.pi / 2 + 0.2
    cut_start_s: float = 2.0
    cut_s: float = 3.6
    duration_s: float = 6.0

    def position_m(self, t: float) -> np.ndarray:
        """(3,) intended hand position at trial time ``t`` s."""
        return np.array(self.position_xyz(t))

    def position_xyz(self, t: float) -> tuple[float, float, float]:
        """``position_m`` as plain floats (the 1 kHz path)."""
        z0 = self.start_m[2]
        z = z0 + (self.lower_to_z_m - z0) * min_jerk(t / self.lower_s)
        angle = self.end_angle_rad * min_jerk((t - self.cut_start_s) / self.cut_s)
        cx, cy = self.center_m
        return (cx + self.radius_m * math.cos(angle), cy + self.radius_m * math.sin(angle), z)

    def stretched(self, factor: float) -> "CakeHandPlan":
        """The same plan with its motion timing scaled by ``factor``."""
        return replace(self, lower_s=self.lower_s * factor, cut_start_s=self.cut_start_s * factor,
                       cut_s=self.cut_s * factor)


@dataclass(frozen=True)
class HandTrial:
    """One trial's realisation of a person: plan, true Γ (3, 3) N/m, Ψ (3, 3) N·s/m, fatigue."""

    plan: DoorHandPlan | CakeHandPlan
    stiffness_n_m: np.ndarray
    damping_n_s_m: np.ndarray
    fatigue_rate_per_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("stiffness_n_m", "damping_n_s_m"):
            mat = np.array(getattr(self, name), dtype=float)
            if mat.shape != (3, 3) or not np.all(np.isfinite(mat)):
                raise ValueError(f"{name} must be a finite (3, 3) matrix; got {mat.tolist()}")
            object.__setattr__(self, name, mat)
        # Row tuples for the 1 kHz path: 3×3 products in plain floats beat NumPy's call overhead.
        object.__setattr__(self, "_g", tuple(map(tuple, self.stiffness_n_m.tolist())))
        object.__setattr__(self, "_p", tuple(map(tuple, self.damping_n_s_m.tolist())))

    def hand_position_m(self, t: float) -> np.ndarray:
        """(3,) true hand point a_h(t), m."""
        return self.plan.position_m(t)

    def coupling_force_n(self, t: float, position_m, velocity_m_s) -> np.ndarray:
        """(3,) force the person applies to the hand side, N: c(t)·Γ(a_h − a_r) − Ψ ȧ_r."""
        return np.array(self.coupling_xyz(t, tuple(position_m), tuple(velocity_m_s))[0])

    def coupling_xyz(self, t: float, position, velocity):
        """(force, hand point) as float tuples from float sequences: the device's per-step call."""
        hx, hy, hz = hand = self.plan.position_xyz(t)
        x, y, z = position
        vx, vy, vz = velocity
        c = math.exp(-self.fatigue_rate_per_s * t) if self.fatigue_rate_per_s else 1.0
        dx, dy, dz = c * (hx - x), c * (hy - y), c * (hz - z)
        g0, g1, g2 = self._g
        p0, p1, p2 = self._p
        force = (
            g0[0] * dx + g0[1] * dy + g0[2] * dz - (p0[0] * vx + p0[1] * vy + p0[2] * vz),
            g1[0] * dx + g1[1] * dy + g1[2] * dz - (p1[0] * vx + p1[1] * vy + p1[2] * vz),
            g2[0] * dx + g2[1] * dy + g2[2] * dz - (p2[0] * vx + p2[1] * vy + p2[2] * vz),
        )
        return force, hand


@dataclass(frozen=True)
class Person:
    """A person holding the handle for one task: array, spring weights, plan and variability."""

    name: str
    task_name: str
    array: SpringArray
    weights: tuple[float, ...]
    plan: DoorHandPlan | CakeHandPlan
    damping_n_s_m: float = NOMINAL_DAMPING_N_S_M
    damping_spread: float = 0.0
    timing_jitter: float = 0.0
    fatigue_rate_per_s: float = 0.0
    seed: int | None = None

    @property
    def stiffness_n_m(self) -> np.ndarray:
        """(3, 3) this person's true Γ, N/m."""
        return self.array.matrix(self.weights)

    @property
    def nominal_stiffness_n_m(self) -> np.ndarray:
        """(3, 3) the pre-selected Γ eq. 2 uses: the therapist's full array, N/m."""
        return self.array.matrix()

    @property
    def nominal_damping_n_s_m(self) -> np.ndarray:
        """(3, 3) the pre-selected Ψ eq. 2 uses: the therapist's mean damper, N·s/m."""
        return NOMINAL_DAMPING_N_S_M * np.eye(3)

    @property
    def duration_s(self) -> float:
        """Length of one trial (the plan's), s."""
        return float(self.plan.duration_s)

    def trial(self, seed: int | None = None) -> HandTrial:
        """Draw one trial's damper and timing from ``seed`` (or the person's own seed)."""
        rng = np.random.default_rng(self.seed if seed is None else seed)
        psi = self.damping_n_s_m * (1.0 + self.damping_spread * rng.uniform(-1.0, 1.0))
        stretch = float(np.clip(1.0 + self.timing_jitter * rng.standard_normal(), 0.8, 1.2))
        return HandTrial(
            plan=self.plan.stretched(stretch),
            stiffness_n_m=self.stiffness_n_m,
            damping_n_s_m=psi * np.eye(3),
            fatigue_rate_per_s=self.fatigue_rate_per_s,
        )


@dataclass(frozen=True)
class Therapist(Person):
    """Symmetric array; Ψ randomised per trial by ±50 %, timing jitter 3 %."""

    damping_spread: float = 0.5
    timing_jitter: float = 0.03


@dataclass(frozen=True)
class Patient(Person):
    """Array with springs removed to ``impairment`` along the preset's order; nominal Ψ."""

    impairment: float = 0.0
    timing_jitter: float = 0.02


def _plan_for(task: Task) -> DoorHandPlan | CakeHandPlan:
    if isinstance(task, DoorTask):
        return DoorHandPlan(start_m=tuple(task.start_position_m))
    if isinstance(task, CakeTask):
        lead_m = 0.03  # the hand aims 3 cm below the target depth; the knife lags the hand
        return CakeHandPlan(
            start_m=tuple(task.start_position_m),
            lower_to_z_m=task.surface_height_m - task.target_depth_m - lead_m,
            center_m=task.arc_center_m,
            radius_m=task.arc_radius_m,
            end_angle_rad=task.arc_angle_rad + 0.2,
        )
    raise UnknownNameError(f"no hand plan for task {task!r}")


def _weights(array: SpringArray, order: tuple[str, ...], impairment: float) -> tuple[float, ...]:
    n = len(order)
    lost = {name: min(max(n * impairment - rank, 0.0), 1.0) for rank, name in enumerate(order)}
    return tuple(1.0 - lost.get(name, 0.0) for name in array.names)


def make_person(
    name: str,
    task: str | Task,
    impairment: float | None = None,
    fatigue_rate_per_s: float = 0.0,
    seed: int | None = None,
) -> Person:
    """A person by preset name: "therapist", "healthy", "patient-1", "patient-2".

    ``impairment`` (patients only) in [0, 1] overrides the preset's level along its removal
    order; ``fatigue_rate_per_s`` ≥ 0 decays the spring force as exp(−rate·t).
    """
    task = make_task(task)
    if fatigue_rate_per_s < 0 or not math.isfinite(fatigue_rate_per_s):
        raise ValueError(f"fatigue_rate_per_s must be finite and >= 0; got {fatigue_rate_per_s}")
    if impairment is not None and not 0.0 <= impairment <= 1.0:
        raise ValueError(f"impairment must be in [0, 1]; got {impairment}")
    array = door_array() if task.name == "door" else cake_array()
    plan = _plan_for(task)
    common = dict(task_name=task.name, array=array, plan=plan,
                  fatigue_rate_per_s=fatigue_rate_per_s, seed=seed)
    if name == "therapist":
        if impairment:
            raise ValueError(f"a therapist has no impairment; got {impairment}")
        return Therapist(name=name, weights=(1.0,) * len(array.names), **common)
    if name == "healthy":
        return Patient(name=name, weights=(1.0,) * len(array.names), impairment=0.0, **common)
    presets = PRESETS[task.name]
    if name not in presets:
        known = ["therapist", "healthy", *sorted(presets)]
        raise UnknownNameError(f"unknown person {name!r} for task {task.name!r}; known: {known}")
    order, n_lost = presets[name]
    level = n_lost / len(order) if impairment is None else float(impairment)
    return Patient(name=name, weights=_weights(array, order, level), impairment=level, **common)
