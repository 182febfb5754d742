"""Request and response bodies: ``*Create`` for what a client sends, ``*Public`` for what it gets.

Every request body forbids unknown fields, so personal data (``name``, ``birthdate``...) cannot be
slipped in next to a pseudonymous id.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from clinic.security import MAX_ROTATION_GRACE_S, MAX_TOKEN_LIFETIME_S, MIN_TOKEN_LIFETIME_S, Role
from clinic.state_machine import SessionState, TrialKind, TrialStatus
from wire.tasks import CONTROLLER_LAWS, CONTROLLERS, DEFAULT_CONTROLLER, TASK_NAMES

PATIENT_ID = r"^P-[0-9]{3,12}$"
THERAPIST_ID = r"^T-[0-9]{3,12}$"
DEVICE_ID = r"^[a-z0-9][a-z0-9_-]{0,62}$"
PERSON_PRESET = r"^[a-z][a-z0-9-]{0,31}$"
OPAQUE_ID = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
# The names a request may give are the task catalogue's (wire/tasks.py), not a copy of them.
TaskId = Literal[TASK_NAMES]  # type: ignore[valid-type]
ControllerName = Literal[CONTROLLERS]  # type: ignore[valid-type]
_CONTROLLER_HELP = " or ".join(f"{name!r} ({law})" for name, law in CONTROLLER_LAWS.items())
_CONTROLLER_NAMES = " | ".join(map(repr, CONTROLLERS))

PatientId = Annotated[str, Field(pattern=PATIENT_ID, examples=["P-001"],
                                 description="Pseudonymous patient id: 'P-' and 3-12 digits.")]
TherapistId = Annotated[str, Field(pattern=THERAPIST_ID, examples=["T-001"],
                                   description="Pseudonymous therapist id: 'T-' and 3-12 digits.")]
DeviceId = Annotated[str, Field(pattern=DEVICE_ID, examples=["sim-1"])]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorBody(BaseModel):
    """Every 4xx/5xx except 422: ``detail`` says what is wrong."""

    detail: str = Field(examples=["cannot train in state 'created': training needs the session "
                                  "in 'demonstrating'"])


# ---------------------------------------------------------------- people
class PatientCreate(_Request):
    patient_id: PatientId


class PatientPublic(BaseModel):
    patient_id: str
    created_at: str


class TherapistCreate(_Request):
    therapist_id: TherapistId


class TherapistPublic(BaseModel):
    therapist_id: str
    created_at: str


# ---------------------------------------------------------------- tasks and devices
class ParameterPublic(BaseModel):
    name: str
    unit: str
    default: float
    minimum: float
    maximum: float
    description: str


class TaskPublic(BaseModel):
    task_id: TaskId
    title: str
    description: str
    nominal_duration_s: float
    recommended_demonstrations: int
    parameters: list[ParameterPublic]


class DeviceLoopPublic(BaseModel):
    """The gateway's control loop as its last status reports it (published ~2 Hz)."""

    loop_rate_hz: float = Field(description="Cycles per second over the last status interval.")
    period_jitter_us: float = Field(description="Std of the cycle period over that interval, µs.")
    max_lateness_us: float = Field(description="Worst start after its deadline in it, µs.")
    late_cycles: int = Field(description="Cumulative: cycles started late.")
    skipped_cycles: int = Field(description="Cumulative: deadlines skipped after a stall.")
    watchdog_trips: int = Field(description="Cumulative: stale-command watchdog trips.")
    commands_stale: int = Field(description="Cumulative: cycles whose latest command was too old.")
    uptime_s: float


class DevicePublic(BaseModel):
    device_id: str
    online: bool = Field(description="From the device's Zenoh liveliness token.")
    state: str = Field(examples=["idle"], description="idle | running | protective_stop | fault | unknown")
    faults: list[str]
    current_trial_id: str | None
    kind: str = Field(examples=["mujoco"])
    last_seen_ns: int | None
    loop: DeviceLoopPublic | None = Field(None, description="Loop health; null until the "
                                                             "device has published a status.")


class StreamTicketPublic(BaseModel):
    """A single-use ticket for one telemetry stream of one device (see the ticket route)."""

    ticket: str = Field(description="Shown once; opens one stream, then it is used up.")
    device_id: str
    expires_in_s: float = Field(description="Unused, the ticket is refused after this long.")
    url: str = Field(description="The stream's path with the ticket, for `new EventSource(url)`.")


# ---------------------------------------------------------------- sessions and trials
class SessionCreate(_Request):
    task: TaskId
    patient_id: PatientId
    therapist_id: TherapistId
    device_id: DeviceId
    parameters: dict[str, float] = Field(default_factory=dict, max_length=16,
                                         examples=[{"duration_s": 16.0}],
                                         description="Task parameters (see GET /tasks).")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"task": "door", "patient_id": "P-001", "therapist_id": "T-001", "device_id": "sim-1"}]})


class SessionPublic(BaseModel):
    session_id: str
    task: TaskId
    patient_id: str
    therapist_id: str
    device_id: str
    state: SessionState
    parameters: dict[str, float]
    model_version: str | None
    last_error: str | None = Field(description="Why the last training or abort happened.")
    allowed_actions: list[str] = Field(description="Events the state machine accepts now.")
    created_at: str
    updated_at: str
    ended_at: str | None


class DemonstrationCreate(_Request):
    person: str = Field("therapist", pattern=PERSON_PRESET,
                        description="Simulator person preset doing the demonstration.")
    impairment: float | None = Field(None, ge=0.0, le=1.0)
    seed: int | None = Field(None, ge=0, le=2**31 - 1, description="Simulator seed.")


class ReproductionCreate(_Request):
    person: str = Field(pattern=PERSON_PRESET, examples=["patient-1"],
                        description="Simulator person preset: patient-1, patient-2, healthy, ...")
    impairment: float | None = Field(None, ge=0.0, le=1.0,
                                     description="Impairment level 0..1; null = the preset's own.")
    assist: bool = Field(True, description="Assistance from the session's model on/off.")
    controller: ControllerName = Field(
        DEFAULT_CONTROLLER, description=f"Assist control law when assist is on: {_CONTROLLER_HELP}.")
    seed: int | None = Field(None, ge=0, le=2**31 - 1, description="Simulator seed.")

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"person": "patient-1", "assist": True, "controller": DEFAULT_CONTROLLER, "seed": 7}]})


class TrainCreate(_Request):
    trial_ids: list[Annotated[str, Field(pattern=OPAQUE_ID)]] | None = Field(
        None, max_length=1000, description="Demonstrations to fit on; null = all usable ones.")
    promote: bool = Field(False, description="Make the new version current once trained.")


class AdoptModel(_Request):
    version_id: str = Field(pattern=OPAQUE_ID, examples=["current"],
                            description="A version id, or 'current' for the task's current one.")


class AbortCreate(_Request):
    reason: str = Field("aborted by operator", min_length=1, max_length=200,
                        pattern=r"^[^\x00-\x1f]*$")


class TrialPublic(BaseModel):
    trial_id: str
    session_id: str
    seq: int
    kind: TrialKind
    person: str
    impairment: float | None
    assist: bool
    controller: str | None = Field(None, description=f"Assist control law ({_CONTROLLER_NAMES}); "
                                                     "null without assist.")
    model_version: str | None
    device_id: str
    device_trial_id: int | None = Field(description="The device's own number for the trial.")
    seed: int | None
    status: TrialStatus
    reason: str | None
    metrics: dict[str, Any] = Field(examples=[{"completed": True, "force_rmse_n": 1.2,
                                               "in_band_fraction": 0.9, "mean_assist_n": 0.8,
                                               "peak_assist_n": 3.5, "patient_share": 0.74}])
    recording_accepted: bool | None
    recording_reason: str | None
    recording_id: str | None = Field(None, description="The learner's id of the recording.")
    started_at: str
    ended_at: str | None


Vec3 = Annotated[list[float | None], Field(min_length=3, max_length=3)]


class TrialSamplesPublic(BaseModel):
    """A recorded trial's time series (device base frame, SI units), decimated to ``rate_hz``."""

    trial_id: str
    session_id: str
    kind: TrialKind
    rate_hz: float = Field(description="Actual rate after decimation of the 1 kHz recording.")
    n_samples: int
    time_s: list[float | None] = Field(description="(n,) time since the trial's start, s.")
    position_m: list[Vec3] = Field(description="(n, 3) handle position, m.")
    velocity_m_s: list[Vec3] = Field(description="(n, 3) handle velocity, m/s.")
    force_n: list[Vec3] = Field(description="(n, 3) force of the hand on the robot, N.")
    assist_force_n: list[Vec3] = Field(description="(n, 3) assist force actually applied, N.")
    recording_id: str = Field(description="The learner's id of the recording.")
    source: str = Field(description="How the learner got the samples (stream / repaired).")

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "trial_id": "t-0123456789ab", "session_id": "s-0123456789ab", "kind": "demonstration",
        "rate_hz": 50.0, "n_samples": 2, "time_s": [0.0, 0.02],
        "position_m": [[0.0, 0.0, 0.0], [0.0001, 0.0, 0.0]],
        "velocity_m_s": [[0.0, 0.0, 0.0], [0.005, 0.0, 0.0]],
        "force_n": [[4.0, 0.0, 0.0], [4.2, 0.0, 0.0]],
        "assist_force_n": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
        "recording_id": "hd2-1-3-1717000000000", "source": "stream"}]})


class JobPublic(BaseModel):
    job_id: str
    session_id: str
    trial_ids: list[str]
    state: Literal["queued", "running", "succeeded", "failed"]
    progress: float
    model_version: str | None
    error: str | None
    promote: bool
    created_at: str
    updated_at: str


# ---------------------------------------------------------------- models
class ModelVersionPublic(BaseModel):
    version_id: str
    task: str
    created_ns: int
    current: bool
    device_id: str | None
    therapist_id: str | None
    trial_ids: list[str]
    n_components: int | None = Field(description="K, the number of Gaussian components.")
    metadata: dict[str, Any]


class ModelVersionList(BaseModel):
    task: TaskId
    current: str | None
    versions: list[ModelVersionPublic]


class ModelSurfacePublic(BaseModel):
    hand_m: list[float] = Field(description="(m,) hand positions of the grid, m.")
    time_s: list[float] = Field(description="(n,) times of the grid, s.")
    mean_n: list[list[float]] = Field(description="(n, m) E[r | h, t], N.")
    std_n: list[list[float]] = Field(description="(n, m) its standard deviation, N.")


class ModelProfilePublic(BaseModel):
    """What a model version learnt: the therapist's force over the task and its variability."""

    task: TaskId
    version_id: str
    axes: list[int] = Field(description="Device axes of the model's dimensions (0=x, 1=y, 2=z).")
    time_s: list[float] = Field(description="(n,) time grid over the demonstrated range, s.")
    mean_n: list[list[float]] = Field(description="(n, p) E[r | t]: the therapist's expected force, N.")
    std_n: list[list[float]] = Field(description="(n, p) its standard deviation per axis (the band is ±2σ), N.")
    surface: ModelSurfacePublic | None = Field(None, description="E[r | h, t] over (h, t) for a 1-D task.")


class PromoteCreate(_Request):
    version_id: str = Field(pattern=OPAQUE_ID)


# ---------------------------------------------------------------- tokens and audit
_LIFETIME = Field(None, ge=MIN_TOKEN_LIFETIME_S, le=MAX_TOKEN_LIFETIME_S, examples=[43200],
                  description="Seconds until the token expires; default: the service's "
                              "(12 h, one clinical shift). At most 90 days.")


class TokenCreate(_Request):
    role: Role
    label: str = Field(pattern=r"^[A-Za-z0-9 ._-]{1,64}$", examples=["demo driver"])
    lifetime_s: int | None = _LIFETIME


class TokenRotate(_Request):
    grace_s: int = Field(0, ge=0, le=MAX_ROTATION_GRACE_S,
                         description="Seconds the old token keeps working (0: revoked now).")
    lifetime_s: int | None = Field(None, ge=MIN_TOKEN_LIFETIME_S, le=MAX_TOKEN_LIFETIME_S,
                                   description="Lifetime of the new token, s; default: the old "
                                               "token's lifetime.")


class TokenPublic(BaseModel):
    token_id: str
    role: Role
    label: str
    created_at: str
    created_by: str | None
    expires_at: str = Field(description="From this instant on the token is refused with 401.")
    revoked_at: str | None = Field(description="Refused from this instant on (may be in the "
                                               "future: a rotated token's grace).")
    replaced_by: str | None = Field(description="The token that replaced this one by rotation.")


class TokenCreated(TokenPublic):
    token: str = Field(description="The bearer token. Shown once; only its hash is stored.")


class AuditEntry(BaseModel):
    audit_id: int
    at: str
    request_id: str
    token_id: str | None
    role: str | None
    method: str
    path: str
    action: str | None
    outcome: int = Field(description="HTTP status of the response; 102 while the action is "
                                     "under way (or was, when the service stopped before "
                                     "answering).")
    detail: str | None


class Health(BaseModel):
    status: Literal["ok"]
    schema_version: int
    devices_online: int | None = Field(description="null if the bus did not answer.")
