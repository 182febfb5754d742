"""The task catalogue: the rehabilitation tasks every service agrees on (pure, standard library).

A task's name is what travels on the wire (``ForceCommand.task``, ``start_trial``'s ``task``,
``{p}/models/{task}/...``), so the list of tasks belongs with the wire contract. For each task
of the paper it holds the device axes the task uses (the dimensions of its model's force and
hand: door p = q = 1 on x, cake p = q = 3), its time limit (a trial's length unless one is asked
for) and the trial lengths the clinic may ask for.

The hand model's constants are the device's, not a task's: eq. 2 estimates the hand from the
handle with the pre-selected nominal therapist matrices Γ (:data:`HAND_STIFFNESS_N_M`) and Ψ
(:data:`HAND_DAMPING_N_S_M`), the same values for the learner's fit (and inside every model
package) and the assist's estimate; the simulator builds its simulated therapists around them.

Who reads it: ``simulator.tasks`` (each task class's name, axes and time limit),
``simulator.people`` (the therapist's Γ, Ψ), the learner's training specs (``learner.main``),
the gateway's trial checks, the clinic's task list (``clinic.tasks``) and its REST schemas
(``clinic.api.schemas``: the task and controller names a request may give). The task *physics*
(what the robot renders, how a trial is judged) is ``simulator.tasks``'s, which the gateway also
renders on a real HD2.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ADAPTIVE_CONTROLLER", "CONTROLLER_LAWS", "CONTROLLERS", "DEFAULT_CONTROLLER", "FIXED_GAIN_CONTROLLER",
    "HAND_DAMPING_N_S_M", "HAND_STIFFNESS_N_M", "TASKS", "TASK_NAMES", "TaskSpec",
]  # fmt: skip

#: Γ of eq. 2, N/m on each axis: the nominal therapist's spring array (the paper's pre-selected
#: stiffness matrix, here k·I).
HAND_STIFFNESS_N_M = 200.0
#: Ψ of eq. 2, N·s/m on each axis: the nominal therapist arm damper's mean.
HAND_DAMPING_N_S_M = 10.0

#: The assist's control laws a trial may ask for: the paper's adaptive PID, and the same PID
#: with fixed gains (the baseline it is compared with).
ADAPTIVE_CONTROLLER = "adaptive"
FIXED_GAIN_CONTROLLER = "fixed"
#: Each law with what it is for a clinician.
CONTROLLER_LAWS: dict[str, str] = {
    ADAPTIVE_CONTROLLER: "the adaptive PID",
    FIXED_GAIN_CONTROLLER: "the fixed-gain baseline, for comparison",
}
CONTROLLERS: tuple[str, ...] = tuple(CONTROLLER_LAWS)
#: The law of a trial that names none.
DEFAULT_CONTROLLER = ADAPTIVE_CONTROLLER


@dataclass(frozen=True)
class TaskSpec:
    """One task: its name, device axes, time limit and the trial lengths a clinic may ask for."""

    name: str
    axes: tuple[int, ...]  # device axes (0 = x, 1 = y, 2 = z) the model's force and hand span
    time_limit_s: float  # a trial's length unless one is asked for; success must come within it
    min_duration_s: float  # shortest trial the clinic may ask for
    max_duration_s: float  # longest

    def __post_init__(self) -> None:
        if not self.axes or len(set(self.axes)) != len(self.axes) or not set(self.axes) <= {0, 1, 2}:
            raise ValueError(f"task {self.name!r}: axes {self.axes} must be distinct device axes 0..2")
        if not 0 < self.min_duration_s <= self.time_limit_s <= self.max_duration_s:
            raise ValueError(f"task {self.name!r}: need 0 < min_duration_s ({self.min_duration_s}) <= "
                             f"time_limit_s ({self.time_limit_s}) <= max_duration_s ({self.max_duration_s})")


TASKS: dict[str, TaskSpec] = {
    # the paper's ~16 s door demonstrations; the door opens along x
    "door": TaskSpec("door", axes=(0,), time_limit_s=16.0, min_duration_s=4.0, max_duration_s=60.0),
    # the paper's ~6 s cake demonstrations: down in z, then an arc in x-y
    "cake": TaskSpec("cake", axes=(0, 1, 2), time_limit_s=6.0, min_duration_s=2.0, max_duration_s=30.0),
}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)

