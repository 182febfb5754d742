"""``ZenohBus`` — :class:`clinic.bus.ClinicBus` over the real system (``wire/`` on Zenoh).

What it declares on the session (``{p}`` = prefix):

* liveliness subscriber ``{p}/alive/**`` (history): gateways = devices online, learners, assists;
* subscribers ``{p}/device/*/status`` (DeviceStatus), ``{p}/device/*/fault`` (FaultEvent:
  watchdog / device faults between two statuses), ``{p}/device/*/session`` (SessionEvent),
  ``{p}/assist/*/status`` (the assist's counters: which model it holds per task),
  ``{p}/assist/*/status/performance`` (its per-trial TrialSummary) and ``{p}/learner/recordings``
  (RecordingEvent: a trial's recording stored or refused — a demonstration's end waits for it
  instead of polling the learner, and asks the learner only every ``recording_retry_s`` in case
  the event was missed, e.g. published while this service was down);
* per telemetry stream, a subscriber on ``{p}/device/{dev}/state`` (undeclared when it closes).

Commands are ``wire.rpc.call`` requests to ``{p}/device/{dev}/control`` and
``{p}/learner/control``. A trial end is the gateway's ``trial_ended`` merged with the assist's
summary of the same trial: the two arrive independently, so the end waits briefly for the
summary, then asks the assist's queryable (``?trial_id=N``), then gives up and says so in the
metrics (``assist_summary_missing``). That work runs on a small worker pool, never on a zenoh
callback thread. Translations live in :mod:`clinic.wire_mapping`.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor

import zenoh

from clinic import bus as busmod
from clinic.zenoh_devices import DeviceDirectory
from clinic.zenoh_learner import LearnerClient
from clinic.zenoh_state import _Device, _Live, _Trial
from clinic.zenoh_telemetry import TelemetryBridge
from clinic.zenoh_trials import TrialCorrelator
from wire.keys import Keys
from wire.messages import DecodeCounters, RecordingEvent

__all__ = ["ZenohBus"]


class ZenohBus(DeviceDirectory, TrialCorrelator, LearnerClient, TelemetryBridge):
    """The clinic's bus on a zenoh session (see the module docstring). Its parts by job:
    :class:`DeviceDirectory` (clinic.zenoh_devices), :class:`TrialCorrelator`
    (clinic.zenoh_trials), :class:`LearnerClient` (clinic.zenoh_learner),
    :class:`TelemetryBridge` (clinic.zenoh_telemetry); this class makes what they share."""

    def __init__(self, session, keys_prefix: str = "rehab", *, timeout_s: float = 5.0,
                 summary_wait_s: float = 1.5, recording_timeout_s: float = 12.0,
                 recording_retry_s: float = 1.0, job_poll_s: float = 0.5,
                 owns_session: bool = False) -> None:  # fmt: skip
        self.session, self.keys = session, Keys(keys_prefix)
        self.timeout_s, self.summary_wait_s = timeout_s, summary_wait_s
        self.recording_timeout_s, self.job_poll_s = recording_timeout_s, job_poll_s
        self.recording_retry_s = recording_retry_s
        self._owns_session = owns_session
        self.counters = {name: DecodeCounters() for name in ("status", "fault", "session", "assist", "state",
                                                             "recording")}  # fmt: skip
        self._lock = threading.RLock()
        self._summary_arrived = threading.Condition(self._lock)
        self._recording_arrived = threading.Condition(self._lock)
        self._recording_events: OrderedDict[str, RecordingEvent] = OrderedDict()  # by trial uid
        self._devices: dict[str, _Device] = {}
        self._live = _Live()
        self._trials: dict[str, _Trial] = {}  # clinic trial id -> what the bus knows of it
        self._by_number: dict[tuple[str, int], str] = {}  # (device, device no.) -> clinic id
        self._started: dict[tuple[str, int], tuple[str, int]] = {}  # -> (session_id, stamp_ns)
        self._summaries: OrderedDict[tuple[str, int, str], dict] = OrderedDict()
        self._assist_models: dict[str, dict] = {}  # device -> {task: {"model_id", "version"}}
        self._trial_of_uid: dict[str, str] = {}
        self._trial_callbacks: list[busmod.TrialEndedCallback] = []
        self._job_callbacks: list[busmod.JobEndedCallback] = []
        self._lost_callbacks: list = []  # (device_id) -> None, on a gateway's liveliness loss
        self._learner_callbacks: list = []  # () -> None, when a learner comes online
        self._stored_callbacks: list = []  # (RecordingStored) -> None, when the learner says so
        self._watched_jobs: set[str] = set()
        self._streams: dict[str, list] = {}  # device -> [(loop, queue)] of open telemetry streams
        self._workers = ThreadPoolExecutor(max_workers=2, thread_name_prefix="zenoh-bus")
        self._stop = threading.Event()
        p = self.keys.prefix
        self._declared = [
            session.liveliness().declare_subscriber(f"{p}/alive/**", self._on_alive, history=True),
            session.declare_subscriber(self.keys.all_devices("status"), self._on_status),
            session.declare_subscriber(self.keys.all_devices("fault"), self._on_fault),
            session.declare_subscriber(self.keys.all_devices("session"), self._on_session),
            session.declare_subscriber(f"{p}/assist/*/status", self._on_assist_status),
            session.declare_subscriber(self.keys.all_trial_summaries, self._on_summary),
            session.declare_subscriber(self.keys.learner_recordings, self._on_recording),
        ]
        self._prime_liveliness(f"{p}/alive/**", 1.0)
        self._job_thread = threading.Thread(target=self._watch_jobs, name="zenoh-bus-jobs", daemon=True)
        self._job_thread.start()

    @classmethod
    def from_args(cls, args, *, timeout_s: float = 5.0) -> "ZenohBus":
        """A bus on a new session from the network flags (``wire.network.add_network_arguments``)."""
        from wire.network import NetworkSettings

        settings = NetworkSettings.from_args(args).require_secure()
        return cls(settings.open_session(), settings.prefix, timeout_s=timeout_s, owns_session=True)

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        for entity in self._declared:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self._workers.shutdown(wait=False, cancel_futures=True)
        for device in list(self._streams):
            self._end_streams(device)
        if self._owns_session:
            self.session.close()

    @staticmethod
    def _chunk_after(key: str, marker: str) -> str:
        parts = str(key).split("/")
        return parts[parts.index(marker) + 1] if marker in parts[:-1] else ""

    def _callbacks(self, which: list) -> list:
        with self._lock:
            return list(which)
