"""Key expressions of the rehab system, built in one place.

Layout (``{p}`` = prefix, default ``rehab``; ``{dev}`` = device id)::

    {p}/device/{dev}/state               StateBatch (every 1 kHz sample), express/REAL_TIME/DROP
    {p}/device/{dev}/command             ForceCommand (one per StateBatch), express/REAL_TIME/DROP
    {p}/device/{dev}/session             SessionEvent (trial_started / trial_ended / phase)
    {p}/device/{dev}/status              DeviceStatus counters, ~2 Hz
    {p}/device/{dev}/fault               FaultEvent
    {p}/device/{dev}/control             queryable: ControlRequest -> ControlReply
    {p}/device/{dev}/trial/{trial_id}    queryable: TrialRecord (device-side record of a trial)
    {p}/assist/{dev}/status              ServiceStatus of the assist service for that device
    {p}/assist/{dev}/status/performance  TrialSummary when a trial ends; queryable (?trial_id=N)
    {p}/models/{task}/current            ModelAnnouncement (latest version of the task's model)
    {p}/models/{task}/versions/{model_id}  queryable: ModelBlob
    {p}/learner/control                  queryable: ControlRequest -> ControlReply
    {p}/learner/recordings               RecordingEvent (a trial's recording stored / refused)
    {p}/learner/jobs                     JobEvent (a training job ended: succeeded / failed)
    {p}/alive/{service}/{instance}       liveliness tokens

Sequence numbers and versions travel in payloads, never in keys (publishers are declared once).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from wire.errors import InvalidIdError

# One chunk: no separators, no wildcard/verbatim/reserved characters, no whitespace.
_ID_RE = re.compile(r"^[^/*$#?\s]+$")


def validate_id(value: str, what: str = "id") -> str:
    """Return ``value`` if usable as one key chunk, else raise :class:`InvalidIdError`."""
    if not isinstance(value, str) or not value or not _ID_RE.match(value) or len(value) > 128:
        raise InvalidIdError(
            f"{what} {value!r} must be a non-empty string of at most 128 characters "
            "without '/', '*', '$', '#', '?' or whitespace"
        )
    return value


def validate_prefix(prefix: str) -> str:
    """Return ``prefix`` if every '/'-separated chunk is a valid id (e.g. ``clinic1/rehab``)."""
    if not isinstance(prefix, str) or not prefix:
        raise InvalidIdError(f"prefix {prefix!r} must be a non-empty string")
    for chunk in prefix.split("/"):
        validate_id(chunk, f"prefix chunk of {prefix!r}")
    return prefix


@dataclass(frozen=True)
class Keys:
    """Key expressions for one prefix and (optionally) one device.

    ``Keys(prefix="rehab", device_id="hd2-1").state == "rehab/device/hd2-1/state"``.
    Device-scoped keys need ``device_id``; the others (models, learner, alive) do not.
    """

    prefix: str = "rehab"
    device_id: str | None = None

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)
        if self.device_id is not None:
            validate_id(self.device_id, "device_id")

    def for_device(self, device_id: str) -> "Keys":
        """The same prefix, another device."""
        return Keys(self.prefix, device_id)

    def _dev(self, leaf: str) -> str:
        if self.device_id is None:
            raise InvalidIdError(f"Keys(prefix={self.prefix!r}) has no device_id for {leaf!r}")
        return f"{self.prefix}/device/{self.device_id}/{leaf}"

    # -- device streams ------------------------------------------------------------------
    @property
    def state(self) -> str:
        """The state stream (StateBatch)."""
        return self._dev("state")

    @property
    def command(self) -> str:
        """ForceCommand stream."""
        return self._dev("command")

    @property
    def session(self) -> str:
        """SessionEvent stream."""
        return self._dev("session")

    @property
    def status(self) -> str:
        """DeviceStatus stream."""
        return self._dev("status")

    @property
    def fault(self) -> str:
        """FaultEvent stream."""
        return self._dev("fault")

    @property
    def control(self) -> str:
        """Device control queryable."""
        return self._dev("control")

    def trial(self, trial_id: int) -> str:
        """Queryable serving the device-side record of one trial."""
        if isinstance(trial_id, bool) or not isinstance(trial_id, int) or trial_id < 1:
            raise InvalidIdError(f"trial_id {trial_id!r} must be a positive int")
        return self._dev(f"trial/{trial_id}")

    @property
    def trials(self) -> str:
        """Wildcard over every trial of this device (what the gateway's queryable declares)."""
        return self._dev("trial/*")

    @property
    def assist_status(self) -> str:
        """ServiceStatus of the assist service serving this device."""
        if self.device_id is None:
            raise InvalidIdError("assist_status needs a device_id")
        return f"{self.prefix}/assist/{self.device_id}/status"

    @property
    def trial_summaries(self) -> str:
        """TrialSummary of each trial the assist for this device measured (also its queryable)."""
        return f"{self.assist_status}/performance"

    @property
    def all_trial_summaries(self) -> str:
        """``{prefix}/assist/*/status/performance``: every assist's trial summaries."""
        return f"{self.prefix}/assist/*/status/performance"

    # -- any device ----------------------------------------------------------------------
    def all_devices(self, leaf: str) -> str:
        """``{prefix}/device/*/{leaf}``, e.g. every device's session events."""
        validate_id(leaf, "leaf")
        return f"{self.prefix}/device/*/{leaf}"

    # -- models --------------------------------------------------------------------------
    def model_current(self, task: str) -> str:
        """ModelAnnouncement of the task's current model."""
        return f"{self.prefix}/models/{validate_id(task, 'task')}/current"

    @property
    def all_current_models(self) -> str:
        """Wildcard over every task's ModelAnnouncement (and current-model queryable)."""
        return f"{self.prefix}/models/*/current"

    def model_version(self, task: str, model_id: str) -> str:
        """Queryable of one model blob."""
        validate_id(task, "task")
        return f"{self.prefix}/models/{task}/versions/{validate_id(model_id, 'model_id')}"

    def model_versions(self, task: str) -> str:
        """Wildcard over every stored version of the task's model."""
        return f"{self.prefix}/models/{validate_id(task, 'task')}/versions/*"

    # -- services ------------------------------------------------------------------------
    @property
    def learner_control(self) -> str:
        """Learner control queryable."""
        return f"{self.prefix}/learner/control"

    @property
    def learner_recordings(self) -> str:
        """RecordingEvent: the learner stored (or refused) a trial's recording."""
        return f"{self.prefix}/learner/recordings"

    @property
    def learner_jobs(self) -> str:
        """JobEvent: one of the learner's training jobs ended (succeeded or failed)."""
        return f"{self.prefix}/learner/jobs"

    def alive(self, service: str, instance: str) -> str:
        """Liveliness token of one service instance."""
        validate_id(service, "service")
        return f"{self.prefix}/alive/{service}/{validate_id(instance, 'instance')}"

    def alive_any(self, service: str | None = None) -> str:
        """Wildcard over the tokens of one service (or of every service)."""
        if service is None:
            return f"{self.prefix}/alive/**"
        return f"{self.prefix}/alive/{validate_id(service, 'service')}/*"


def trial_id_from_key(key: str) -> int | None:
    """The trial id at the end of a ``.../trial/{id}`` key, or None if it is not one."""
    head, _, tail = str(key).rpartition("/")
    if not head.endswith("/trial") or not tail.isdigit():
        return None
    value = int(tail)
    return value if value >= 1 else None
