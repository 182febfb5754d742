"""The rehabilitation tasks the service offers and their parameters (a static catalogue).

Which tasks exist, their time limits and the trial lengths one may ask for are the task
catalogue's (:mod:`wire.tasks`, shared by every service); what is added here is what a clinician
reads: a title, a description and how many demonstrations to record.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from clinic.errors import Invalid
from wire.tasks import TASKS as CATALOGUE

__all__ = ["Parameter", "Task", "TASKS", "validate_parameters"]


@dataclass(frozen=True)
class Parameter:
    """A numeric task parameter with its unit and admissible range."""

    name: str
    unit: str
    default: float
    minimum: float
    maximum: float
    description: str


@dataclass(frozen=True)
class Task:
    task_id: str
    title: str
    description: str
    nominal_duration_s: float
    recommended_demonstrations: int
    parameters: tuple[Parameter, ...] = field(default_factory=tuple)


# title, description, recommended demonstrations: one entry per catalogue task (a task added to
# the catalogue without one fails here, at import, not at a clinician's request)
_PRESENTATION: dict[str, tuple[str, str, int]] = {
    "door": ("Door opening",
             "The patient opens a door by its handle; the therapist demonstrates the force profile.", 5),
    "cake": ("Cake cutting",
             "The patient cuts through a cake with a knife held by the robot handle.", 25),
}  # fmt: skip


def _task(name: str) -> Task:
    spec, (title, description, demonstrations) = CATALOGUE[name], _PRESENTATION[name]
    duration = Parameter("duration_s", "s", spec.time_limit_s, spec.min_duration_s, spec.max_duration_s,
                         "length of one trial")  # fmt: skip
    return Task(name, title, description, nominal_duration_s=spec.time_limit_s,
                recommended_demonstrations=demonstrations, parameters=(duration,))  # fmt: skip


TASKS: dict[str, Task] = {name: _task(name) for name in CATALOGUE}


def validate_parameters(task: Task, given: dict[str, Any]) -> dict[str, float]:
    """Defaults merged with ``given``; unknown names and out-of-range values raise Invalid."""
    known = {p.name: p for p in task.parameters}
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise Invalid(f"task {task.task_id!r} has no parameter(s) {unknown}; known: {sorted(known)}",
                      field="parameters")
    out = {p.name: p.default for p in task.parameters}
    for name, value in given.items():
        p = known[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise Invalid(f"parameter {name!r} must be a number; got {value!r}", field="parameters")
        if not p.minimum <= value <= p.maximum:
            raise Invalid(f"parameter {name!r} must be in [{p.minimum}, {p.maximum}] {p.unit}; "
                          f"got {value}", field="parameters")
        out[name] = float(value)
    return out
