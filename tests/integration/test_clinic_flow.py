"""The REST service over the real system: a ``rehab api`` uvicorn process on a free port with its
SQLite file in tmp, a local router, and the gateway (MuJoCo stand-in), learner and assist as
separate processes (``rehab.processes.ProcessGroup``).

The system is started once for the module. The clinical flow records three full-length door
demonstrations (the door plan is 16 s and demonstrations run their whole duration), so it takes
about a minute of real time; the learner-crash test uses 4 s trials.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from rehab.processes import ProcessGroup, ServiceDied, free_port, wait_until
from wire import Keys, ModelAnnouncement, ServiceStatus, decode
from tests.integration.conftest import open_as
from wire.rpc import call

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(300)]

DEVICE = "hd2-1"
KEYS = Keys("rehab", DEVICE)
ASSIST_MEASURES = ("force_rmse_n", "in_band_fraction", "patient_force_rmse_n",
                   "patient_in_band_fraction", "mean_assist_n", "peak_assist_n", "patient_share")


class System:
    """The running processes, an API client with the admin token, and a zenoh session to watch."""

    def __init__(self, root: Path, credentials) -> None:
        self.root = root
        self.credentials = credentials
        self.group = ProcessGroup(root / "logs", credentials=credentials)
        self.endpoint = credentials.endpoint(free_port())
        self.data = root / "learner-data"
        self.db = root / "clinic.sqlite3"
        self.api_port = free_port()
        self.client: httpx.Client | None = None
        self.session = None
        self.as_assist = None
        self.announcements: list[ModelAnnouncement] = []
        self.assist_models: dict = {}
        self._subs: list = []

    def start(self) -> None:
        g, ep = self.group, self.endpoint
        g.start("router", "router", "--listen", ep, *self.credentials.router_args())
        g.start("gateway", "gateway", "--device", "sim", "--device-id", DEVICE, "--connect", ep)
        self.start_learner()
        g.start("assist", "assist", "--device-id", DEVICE, "--connect", ep)
        token = subprocess.run([sys.executable, "-m", "rehab.cli", "api", "create-admin-token",
                                "--db", str(self.db)], capture_output=True, text=True, check=True,
                               timeout=60).stdout.strip().splitlines()[0]
        self.start_api()
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{self.api_port}", timeout=15.0,
                                   headers={"Authorization": f"Bearer {token}"})
        self.session = open_as(self.credentials, "api", ep, 60.0)
        # Model announcements reach the assist (and whoever the router lets subscribe: not the api).
        self.as_assist = open_as(self.credentials, f"assist-{DEVICE}", ep, 60.0)
        self._subs = [
            self.as_assist.declare_subscriber("rehab/models/*/current", self._on_announcement),
            self.session.declare_subscriber(KEYS.assist_status, self._on_assist_status),
        ]
        wait_until(lambda: self.client.get("/health").status_code == 200, 60, "the API",
                   check=g.check)
        wait_until(lambda: self.get(f"/devices/{DEVICE}")["online"], 30, "the gateway online",
                   check=g.check)
        wait_until(lambda: self.alive("assist") and self.alive("learner"), 30,
                   "the assist and learner tokens", check=g.check)

    def start_api(self) -> None:
        self.group.start("api", "api", "--port", str(self.api_port), "--db", str(self.db),
                         "--connect", self.endpoint)

    def start_learner(self) -> None:
        self.group.start("learner", "learner", "--data", str(self.data), "--connect", self.endpoint)

    def alive(self, service: str) -> bool:
        return any(r.ok is not None for r in
                   self.session.liveliness().get(KEYS.alive_any(service), timeout=1.0))

    def learner(self, op: str, params: dict | None = None) -> dict:
        return call(self.session, KEYS.learner_control, op, params or {}, 5.0)

    def _on_announcement(self, sample) -> None:
        self.announcements.append(decode(sample.payload.to_bytes(), ModelAnnouncement))

    def _on_assist_status(self, sample) -> None:
        self.assist_models = decode(sample.payload.to_bytes(), ServiceStatus).counters.get("models", {})

    # -- REST helpers --------------------------------------------------------------------
    def get(self, path: str, **kw) -> dict:
        r = self.client.get(path, **kw)
        assert r.status_code == 200, f"GET {path}: {r.status_code} {r.text}"
        return r.json()

    def post(self, path: str, body: dict | None = None, expect: int = 201) -> dict:
        r = self.client.post(path, json=body)
        assert r.status_code == expect, f"POST {path}: {r.status_code} {r.text}"
        return r.json()

    def check(self, *, but: str = "") -> None:
        """Raise ServiceDied if a service other than ``but`` has exited."""
        for proc in self.group.dead():
            if proc.name != but:
                raise ServiceDied(proc.describe_exit())

    def ended(self, trial_id: str, timeout_s: float, demonstration: bool = False,
              but: str = "") -> dict:
        """Poll the trial until it ended (and, for a demonstration, its recording verdict came)."""
        def done():
            t = self.get(f"/trials/{trial_id}")
            if t["status"] == "running" or (demonstration and t["recording_accepted"] is None):
                return None
            return t
        holder: list[dict] = []
        wait_until(lambda: holder.append(done()) or holder[-1], timeout_s,
                   f"trial {trial_id} to end", poll_s=0.25, check=lambda: self.check(but=but))
        return holder[-1]

    def stop(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        if self.session is not None:
            self.session.close()
        if self.as_assist is not None:
            self.as_assist.close()
        if self.client is not None:
            self.client.close()
        self.group.stop_all()


@pytest.fixture(scope="module")
def system(tmp_path_factory, credentials):
    s = System(tmp_path_factory.mktemp("clinic-flow"), credentials)
    try:
        s.start()
        s.post("/therapists", {"therapist_id": "T-001"})
        s.post("/patients", {"patient_id": "P-001"})
        yield s
    finally:
        s.stop()


def test_demonstrate_train_promote_and_assist_a_patient(system):
    s = system
    session = s.post("/sessions", {"task": "door", "patient_id": "P-001", "therapist_id": "T-001",
                                   "device_id": DEVICE})
    sid = session["session_id"]
    assert session["parameters"]["duration_s"] == 16.0

    demos = []
    for seed in range(3):
        trial = s.post(f"/sessions/{sid}/demonstrations", {"person": "therapist", "seed": seed})
        demos.append(s.ended(trial["trial_id"], 45, demonstration=True))
    for demo in demos:
        assert demo["status"] == "finished", demo
        assert demo["recording_accepted"] is True, demo["recording_reason"]
        assert demo["recording_id"]
        m = demo["metrics"]
        assert m["completed"] is True and m["end_reason"] == "timeout", m  # full-length demos
        assert m["n_samples"] > 0
        assert m["mean_assist_n"] == 0.0  # the assist answered with zero force
    # Every sample the device recorded reached the learner: its stored recording has each
    # trial's n_samples rows (was `n_samples > 15000` of a 16 s trial: a rate floor, which a
    # loaded host's skipped cycles can break without anything being lost).
    stored = {t["trial_uid"]: t["n_samples"] for t in s.learner("trials")["trials"]}
    assert [stored.get(d["recording_id"]) for d in demos] == [d["metrics"]["n_samples"] for d in demos]

    job = s.post(f"/sessions/{sid}/train", {"promote": True}, expect=202)
    # Training completion is applied without anyone polling the job: list (no reconcile on read).
    wait_until(lambda: any(x["session_id"] == sid for x in s.get("/sessions", params={"state": "trained"})),
               90, "the session to be trained", poll_s=0.25, check=s.group.check)
    job = s.get(f"/jobs/{job['job_id']}")
    assert job["state"] == "succeeded", job
    version = job["model_version"]

    wait_until(lambda: any(a.model_id == version for a in s.announcements), 15,
               "the promotion to be announced")
    wait_until(lambda: s.assist_models.get("door", {}).get("model_id") == version, 15,
               "the assist to hold the new model")
    listed = s.get("/models/door/versions")
    assert listed["current"] == version
    assert set(listed["versions"][0]["trial_ids"]) == {d["trial_id"] for d in demos}

    trial = s.post(f"/sessions/{sid}/reproductions",
                   {"person": "patient-1", "assist": True, "controller": "adaptive", "seed": 11})
    assert trial["model_version"] == version and trial["controller"] == "adaptive"
    trial = s.ended(trial["trial_id"], 40)
    assert trial["status"] == "finished", trial
    m = trial["metrics"]
    assert isinstance(m["completed"], bool) and "completion_time_s" in m and "score" in m, m
    for name in ASSIST_MEASURES:
        assert name in m, (name, m)
    assert m["assist_model_id"] == version and m["controller"] == "adaptive", m
    samples = s.get(f"/trials/{trial['trial_id']}/samples", params={"rate_hz": 50})
    n = samples["n_samples"]
    assert samples["rate_hz"] == pytest.approx(50.0, rel=0.05)
    assert n == len(samples["time_s"]) == len(samples["force_n"]) == len(samples["assist_force_n"])
    assert n == pytest.approx(m["n_samples"] / 20, rel=0.1)  # 1 kHz recording at 50 Hz
    demo_samples = s.get(f"/trials/{demos[0]['trial_id']}/samples", params={"rate_hz": 20})
    assert demo_samples["n_samples"] == pytest.approx(16 * 20, abs=3)
    # The assist computed its measures on this trial's samples, each at most once (how many it
    # skipped as too late is a matter of load: `rehab bench loop` measures it, a test must not).
    assert 0 < m["assist_samples"] <= m["n_samples"], m
    assert m["completed"] is True, m
    for name in ASSIST_MEASURES:
        assert m[name] is not None, (name, m)
    assert m["peak_assist_n"] > 0.0 and 0.0 < m["patient_share"] < 1.0, m
    assert max(abs(f[0]) for f in samples["assist_force_n"]) > 0.0


def test_learner_killed_while_recording_keeps_earlier_trials(system):
    s = system
    session = s.post("/sessions", {"task": "door", "patient_id": "P-001", "therapist_id": "T-001",
                                   "device_id": DEVICE, "parameters": {"duration_s": 4.0}})
    sid = session["session_id"]
    first = s.ended(s.post(f"/sessions/{sid}/demonstrations", {"seed": 1})["trial_id"], 30, True)
    assert first["recording_accepted"] is True, first
    before = {t["trial_uid"]: t["n_samples"] for t in s.learner("trials")["trials"]}
    assert first["recording_id"] in before

    second = s.post(f"/sessions/{sid}/demonstrations", {"seed": 2})
    wait_until(lambda: s.learner("status")["recording"].get(DEVICE, 0) > 200, 10,
               "the learner to be recording")
    s.group.kill("learner")
    second = s.ended(second["trial_id"], 30, demonstration=True, but="learner")
    assert second["status"] == "finished"
    assert second["recording_accepted"] is False and "learner" in second["recording_reason"]

    s.start_learner()
    wait_until(lambda: s.alive("learner"), 30, "the restarted learner", check=s.group.check)

    number = second["device_trial_id"]

    def caught_up():
        trials = {t["trial_uid"]: t for t in s.learner("trials")["trials"]}
        new = [u for u, t in trials.items() if u not in before and t["trial_id"] == number]
        return (trials, new[0]) if new else None

    # The restarted learner fetches the trial it missed from the gateway's own record ...
    after, missed = wait_until(caught_up, 30, "the interrupted trial caught up from the gateway's record")
    assert {u: after[u]["n_samples"] for u in before} == before  # every earlier trial intact
    assert after[missed]["source"] == "device" and after[missed]["n_samples"] == pytest.approx(4000, abs=5)
    # ... and the REST service, told the learner is back, agrees: the demonstration is recorded.
    recovered = wait_until(lambda: (t := s.get(f"/trials/{second['trial_id']}"))["recording_accepted"] and t,
                           30, "the REST service to see the recovered recording", poll_s=0.25)
    assert recovered["recording_id"] == missed, recovered
    samples = s.get(f"/trials/{first['trial_id']}/samples", params={"rate_hz": 100})
    assert samples["n_samples"] == pytest.approx(4 * 100, abs=3)
    # the session goes on: the therapist repeats the interrupted demonstration
    again = s.ended(s.post(f"/sessions/{sid}/demonstrations", {"seed": 2})["trial_id"], 30, True)
    assert again["recording_accepted"] is True, again


def test_telemetry_protective_stop_and_rearm(system):
    s = system
    with s.client.stream("GET", f"/devices/{DEVICE}/telemetry",
                         params={"rate_hz": 50, "max_events": 25}) as r:
        assert r.status_code == 200
        events = [line for line in r.iter_lines() if line.startswith("data: ")]
    assert len(events) == 25
    session = s.post("/sessions", {"task": "door", "patient_id": "P-001", "therapist_id": "T-001",
                                   "device_id": DEVICE, "parameters": {"duration_s": 30.0}})
    trial = s.post(f"/sessions/{session['session_id']}/demonstrations", {})
    device = s.post(f"/devices/{DEVICE}/protective-stop", expect=200)
    assert device["state"] == "protective_stop"
    trial = s.ended(trial["trial_id"], 15, demonstration=True)
    assert trial["status"] == "aborted" and trial["reason"] == "estop"
    r = s.client.post(f"/sessions/{session['session_id']}/demonstrations", json={})
    assert r.status_code == 409 and "rearm" in r.json()["detail"]
    assert s.post(f"/devices/{DEVICE}/rearm", expect=200)["state"] == "idle"
    wait_until(lambda: s.get(f"/devices/{DEVICE}")["state"] == "idle", 5, "the device idle")


def running_demonstration(s: System, duration_s: float, seed: int) -> tuple[str, dict]:
    """A new door session's demonstration, once the device runs it: (session id, REST trial)."""
    session = s.post("/sessions", {"task": "door", "patient_id": "P-001", "therapist_id": "T-001",
                                   "device_id": DEVICE, "parameters": {"duration_s": duration_s}})
    sid = session["session_id"]
    trial = s.post(f"/sessions/{sid}/demonstrations", {"seed": seed})
    wait_until(lambda: s.get(f"/devices/{DEVICE}")["current_trial_id"] == trial["trial_id"], 10,
               "the device to run the demonstration", check=s.group.check)
    return sid, trial


def test_gateway_killed_mid_demonstration_ends_trial_device_lost(system):
    """Issue 12: a gateway SIGKILLed during a demonstration and restarted: the REST trial ends
    'device_lost' (the restarted gateway runs no such trial) and the session goes on."""
    s = system
    sid, trial = running_demonstration(s, duration_s=20.0, seed=3)
    s.group.kill("gateway")
    wait_until(lambda: not s.get(f"/devices/{DEVICE}")["online"], 10, "the device offline",
               check=lambda: s.check(but="gateway"))
    s.group.start("gateway", "gateway", "--device", "sim", "--device-id", DEVICE, "--connect",
                  s.endpoint)
    lost = s.ended(trial["trial_id"], 60, demonstration=True)
    assert lost["status"] == "aborted" and lost["reason"] == "device_lost", lost
    assert lost["metrics"]["end_reason"] == "device_lost", lost
    assert lost["recording_accepted"] is False, lost

    wait_until(lambda: s.get(f"/devices/{DEVICE}")["state"] == "idle", 30, "the device idle",
               check=s.group.check)
    again = s.post(f"/sessions/{sid}/demonstrations", {"seed": 4})  # accepted again ...
    again = s.ended(again["trial_id"], 60, demonstration=True)  # ... and completed
    assert again["status"] == "finished" and again["recording_accepted"] is True, again
    trials = s.get(f"/sessions/{sid}/trials")
    assert [t["status"] for t in trials] == ["aborted", "finished"]
    assert s.get(f"/sessions/{sid}")["state"] == "demonstrating"
    # the learner agrees: the lost trial is refused as device_lost, not silently dropped
    refused = s.learner("trials", {"session_id": sid})["refused"]
    assert any(r.startswith("device_lost:") for r in refused.values()), refused
    wait_until(lambda: s.get(f"/devices/{DEVICE}")["state"] == "idle", 10, "the device idle")


def test_api_killed_mid_trial_restarts_with_no_trial_left_running_and_its_audit_intact(system):
    """Issue 12: SIGKILL of the REST service during a trial, then a restart: the trial is not
    left running (ended 'service restarted' and stopped on the device), the audit of the start
    is on disk, and the session accepts and completes a new trial."""
    s = system
    sid, trial = running_demonstration(s, duration_s=8.0, seed=5)
    s.group.kill("api")
    s.start_api()
    wait_until(lambda: s.client.get("/health").status_code == 200, 60, "the restarted API",
               check=s.group.check)
    ended = s.get(f"/trials/{trial['trial_id']}")
    assert ended["status"] == "aborted" and ended["reason"] == "service restarted", ended
    # stopped on the device too: nothing runs that no one watches
    wait_until(lambda: s.get(f"/devices/{DEVICE}")["state"] == "idle", 30, "the device idle",
               check=s.group.check)
    started = [a for a in s.get("/audit", params={"limit": 1000})
               if a["method"] == "POST" and a["path"] == f"/sessions/{sid}/demonstrations"]
    assert started and started[-1]["outcome"] == 201, started
    again = s.ended(s.post(f"/sessions/{sid}/demonstrations", {"seed": 6})["trial_id"], 60, True)
    assert again["status"] == "finished" and again["recording_accepted"] is True, again
