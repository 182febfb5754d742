"""Issue 12's crash rows on three hosts (tests/netns/system.py): each service SIGKILLed mid-trial
on its own host and restarted from its deploy/ file, as its unit would restart it. After each:
no trial left running, the completed recordings kept, no half-written model version, the audit
intact, and the session accepts (and completes) a new trial. The router's host going down and
up: the flows resume (how long after the router listens is printed, never asserted: a test
asserts behaviour, not speed).

Last in the package's order: the system is shared (conftest.py), and every test here leaves
it running again. The invariants are read from the real files the services keep (the learner's
recordings and registry, the REST service's SQLite database), not only through their APIs.
"""

from __future__ import annotations

import sqlite3
import time
from dataclasses import dataclass

import pytest

from learner.model_package import ModelPackage
from learner.recording import RecordingStore
from learner.registry import ModelRegistry
from rehab.processes import wait_until
from tests.netns.system import API_PORT, DEVICE, KEYS, port_open_in
from wire.flags import StateFlags
from wire.rpc import RemoteError, call

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(240)]

_TAKEN = int(StateFlags.COMMAND_TAKEN)


# -- what must survive a crash ---------------------------------------------------------------
@dataclass(frozen=True)
class Kept:
    """What the services had on disk before a crash: recordings (uid -> samples), model
    versions (ids) and the current one, and the audit's row count."""

    recordings: dict[str, int]
    versions: tuple[str, ...]
    current: str | None
    audit_rows: int


def kept(clinic) -> Kept:
    store, registry = RecordingStore(clinic.data / "trials"), ModelRegistry(clinic.data / "models")
    current = registry.current("door")
    with sqlite3.connect(f"file:{clinic.db}?mode=ro", uri=True) as db:
        rows = db.execute("SELECT COUNT(*) FROM audit").fetchone()[0]
    return Kept({u: store.header(u)["n_samples"] for u in store.list()},
                tuple(v.version_id for v in registry.list("door")),
                current.version_id if current else None, rows)  # fmt: skip


def assert_intact(clinic, before: Kept) -> Kept:
    """Every recording and model version kept before is still there and whole, every listed
    version loads, no version is half-written, no temporary file is left, and the audit lost no
    row and is consistent."""
    now = kept(clinic)
    store, registry = RecordingStore(clinic.data / "trials"), ModelRegistry(clinic.data / "models")
    for uid, n in before.recordings.items():
        assert now.recordings.get(uid) == n, f"recording {uid} lost or changed"
        assert store.load(uid).n_samples == n
    assert set(before.versions) <= set(now.versions), "a model version was lost"
    for version_id in now.versions:  # listed = committed: whole, verified, loadable
        ModelPackage.from_bytes(registry.package_bytes("door", version_id)).load_model()
    folder = clinic.data / "models" / "versions" / "door"
    unlisted = {p.stem for p in folder.glob("*.pkg")} - set(now.versions)
    litter = sorted(p.name for p in folder.glob(".*.tmp"))
    print(f"  kept: {len(now.recordings)} recordings, {len(now.versions)} versions (current "
          f"{(now.current or '-')[:12]}), {now.audit_rows} audit rows; unlisted packages "
          f"{len(unlisted)}, temporary files {litter}")  # fmt: skip
    assert now.current == before.current
    assert not litter, "temporary files left (a restarted learner sweeps them)"
    assert now.audit_rows >= before.audit_rows, "audit rows were lost"
    with sqlite3.connect(f"file:{clinic.db}?mode=ro", uri=True) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    return now


# -- REST helpers ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def people(clinic):
    clinic.post("/therapists", {"therapist_id": "T-901"})
    clinic.post("/patients", {"patient_id": "P-901"})


def new_session(clinic, duration_s: float, model: bool = False) -> str:
    session = clinic.post("/sessions", {"task": "door", "patient_id": "P-901", "therapist_id": "T-901",
                                        "device_id": DEVICE, "parameters": {"duration_s": duration_s}})  # fmt: skip
    if model:
        adopted = clinic.post(f"/sessions/{session['session_id']}/model", {"version_id": "current"},
                              expect=200)  # fmt: skip
        assert adopted["state"] == "trained", adopted
    return session["session_id"]


def running_demonstration(clinic, sid: str, seed: int) -> dict:
    trial = clinic.post(f"/sessions/{sid}/demonstrations", {"seed": seed})
    wait_until(lambda: clinic.get(f"/devices/{DEVICE}")["current_trial_id"] == trial["trial_id"], 10,
               "the device to run the demonstration", poll_s=0.05, check=clinic.group.check)  # fmt: skip
    return trial


def ended(clinic, trial_id: str, timeout_s: float, demonstration: bool = False, but: str = "") -> dict:
    """The REST trial once it ended (and, for a demonstration, once its recording verdict came)."""
    holder: list[dict] = []

    def done():
        t = clinic.get(f"/trials/{trial_id}")
        holder.append(t)
        return t["status"] != "running" and not (demonstration and t["recording_accepted"] is None)

    wait_until(done, timeout_s, f"REST trial {trial_id} to end", poll_s=0.25,
               check=lambda: clinic.check(but=but))  # fmt: skip
    return holder[-1]


def audited_start(clinic, sid: str, kind: str = "demonstrations") -> dict:
    rows = [a for a in clinic.get("/audit", params={"limit": 1000})
            if a["method"] == "POST" and a["path"] == f"/sessions/{sid}/{kind}"]  # fmt: skip
    assert rows, f"no audit row for the start of the {kind[:-1]}"
    return rows[-1]


def next_demonstration_completes(clinic, sid: str, seed: int) -> dict:
    """The session accepts a new demonstration, and it is recorded."""
    wait_until(lambda: clinic.get(f"/devices/{DEVICE}")["state"] == "idle", 30, "the device idle",
               poll_s=0.1, check=clinic.group.check)  # fmt: skip
    again = ended(clinic, clinic.post(f"/sessions/{sid}/demonstrations", {"seed": seed})["trial_id"],
                  30, demonstration=True)  # fmt: skip
    assert again["status"] == "finished" and again["recording_accepted"] is True, again
    return again


def learner(clinic, op: str, params: dict | None = None, timeout_s: float = 5.0) -> dict:
    return call(clinic.bus("api"), KEYS.learner_control, op, params or {}, timeout_s)


def learner_alive(clinic) -> bool:
    replies = clinic.bus("api").liveliness().get(KEYS.alive_any("learner"), timeout=1.0)
    return any(r.ok is not None for r in replies)


@pytest.fixture(scope="module")
def recorded(clinic, people):
    """A completed, recorded demonstration before any crash (it must survive every one)."""
    sid = new_session(clinic, duration_s=4.0)
    demo = ended(clinic, clinic.post(f"/sessions/{sid}/demonstrations", {"seed": 20})["trial_id"], 30,
                 demonstration=True)  # fmt: skip
    assert demo["recording_accepted"] is True, demo
    return demo


# -- the crashes -----------------------------------------------------------------------------
def test_sigkill_of_the_gateway_mid_trial(clinic, recorded):
    """The device PC's gateway SIGKILLed mid-demonstration, restarted: the device goes offline,
    the REST trial ends device_lost (the restarted gateway runs no such trial), the learner
    refuses the lost trial saying why, the session completes a new demonstration."""
    sid = new_session(clinic, duration_s=6.0)
    before = kept(clinic)
    trial = running_demonstration(clinic, sid, seed=21)
    clinic.group.kill("gateway")
    t_kill = time.monotonic()
    wait_until(lambda: not clinic.get(f"/devices/{DEVICE}")["online"], 10, "the device offline",
               poll_s=0.05, check=lambda: clinic.check(but="gateway"))  # fmt: skip
    offline_s = time.monotonic() - t_kill
    clinic.restart("gateway")
    lost = ended(clinic, trial["trial_id"], 60, demonstration=True)
    print(f"\ngateway SIGKILLed: device offline after {offline_s:.2f} s; REST trial "
          f"{lost['status']}/{lost['reason']} {time.monotonic() - t_kill:.1f} s after the kill; "
          f"recording: {lost['recording_reason']}")  # fmt: skip
    assert lost["status"] == "aborted" and lost["reason"] == "device_lost", lost
    assert lost["recording_accepted"] is False, lost
    assert audited_start(clinic, sid)["outcome"] == 201
    next_demonstration_completes(clinic, sid, seed=22)
    # the learner agrees once the device started another trial before the lost one's end came
    refused = learner(clinic, "trials", {"session_id": sid})["refused"]
    assert any(r.startswith("device_lost:") for r in refused.values()), refused
    assert_intact(clinic, before)


def test_sigkill_of_the_learner_mid_trial(clinic, recorded):
    """The server's learner SIGKILLed while recording a demonstration, restarted: it fetches the
    trial it missed from the gateway's record, the REST service marks it recorded; earlier
    recordings and versions intact; the session completes a new demonstration."""
    sid = new_session(clinic, duration_s=4.0)
    before = kept(clinic)
    trial = running_demonstration(clinic, sid, seed=23)
    wait_until(lambda: learner(clinic, "status")["recording"].get(DEVICE, 0) > 200, 10,
               "the learner to be recording", poll_s=0.05)  # fmt: skip
    clinic.group.kill("learner")
    t_kill = time.monotonic()
    missed = ended(clinic, trial["trial_id"], 30, demonstration=True, but="learner")
    assert missed["status"] == "finished", missed
    assert missed["recording_accepted"] is False and "learner" in missed["recording_reason"], missed
    clinic.restart("learner")
    recovered = wait_until(lambda: (t := clinic.get(f"/trials/{trial['trial_id']}"))["recording_accepted"]
                           and t, 60, "the REST service to see the recovered recording", poll_s=0.25,
                           check=clinic.group.check)  # fmt: skip
    summary = next(t for t in learner(clinic, "trials", {"session_id": sid})["trials"]
                   if t["trial_uid"] == recovered["recording_id"])  # fmt: skip
    print(f"\nlearner SIGKILLed while recording: the REST trial said {missed['recording_reason']!r}; "
          f"recovered {time.monotonic() - t_kill:.1f} s after the kill as {summary['trial_uid']} "
          f"({summary['n_samples']} samples, source {summary['source']})")  # fmt: skip
    assert summary["source"] == "device" and summary["n_samples"] == pytest.approx(4000, abs=5)
    assert audited_start(clinic, sid)["outcome"] == 201
    next_demonstration_completes(clinic, sid, seed=24)
    assert_intact(clinic, before)


def test_sigkill_of_the_learner_during_training(clinic, recorded):
    """The learner SIGKILLed while a real fit runs in it: no half-written model version (nothing
    new is listed, every listed version loads), earlier versions and recordings intact; after a
    restart a new training (through REST, on the session's demonstrations) succeeds.

    The killed job fits the stored demonstrations repeated to 30 trials: warm, that fit takes
    ~2 s here (3 demonstrations take 0.3 s), so the kill — sent once the job reports it is
    fitting — lands inside the fit, not after it, whatever the host's load."""
    sid = recorded["session_id"]
    for seed in (30, 31):  # REST trains on at least 3 demonstrations
        more = ended(clinic, clinic.post(f"/sessions/{sid}/demonstrations", {"seed": seed})["trial_id"],
                     30, demonstration=True)  # fmt: skip
        assert more["recording_accepted"] is True, more
    before = kept(clinic)
    demos = [t["trial_uid"] for t in learner(clinic, "trials")["trials"]
             if t["task"] == "door" and t["phase"] == "demonstration"]  # fmt: skip
    job = learner(clinic, "train", {"task": "door", "trial_uids": (demos * 30)[:30], "promote": False})
    fitting = wait_until(lambda: (j := learner(clinic, "job", {"job_id": job["job_id"]}))["state"] == "running"
                         and j["progress"] >= 0.2 and j, 60, "the job to be fitting", poll_s=0.01)  # fmt: skip
    clinic.group.kill("learner")
    print(f"\nlearner SIGKILLed during training: the job said {fitting['message']!r} "
          f"({fitting['progress']:.0%})")
    assert fitting["state"] == "running" and fitting["progress"] < 0.9, fitting  # not yet fitted
    after = assert_intact(clinic, before)
    assert after.versions == before.versions, "the killed fit left a version"
    clinic.restart("learner")
    wait_until(lambda: learner_alive(clinic), 60, "the restarted learner", poll_s=0.1,
               check=clinic.group.check)  # fmt: skip
    with pytest.raises(RemoteError, match="no job"):  # the job died with its process: none claims otherwise
        learner(clinic, "job", {"job_id": job["job_id"]})
    rest_job = clinic.post(f"/sessions/{sid}/train", {"promote": False}, expect=202)
    done = wait_until(lambda: (j := clinic.get(f"/jobs/{rest_job['job_id']}"))["state"] in ("succeeded", "failed")
                      and j, 90, "the new training to end", poll_s=0.25, check=clinic.group.check)  # fmt: skip
    print(f"  new training after the restart: {done['state']}, version {str(done['model_version'])[:12]}")
    assert done["state"] == "succeeded", done
    now = assert_intact(clinic, before)
    assert set(now.versions) - set(before.versions) == {done["model_version"]}


def test_sigkill_of_the_api_mid_trial(clinic, recorded):
    """The server's REST service SIGKILLed mid-demonstration, restarted: the trial is not left
    running (aborted 'service restarted', stopped on the device), its start's audit row is on
    disk, the session completes a new demonstration."""
    sid = new_session(clinic, duration_s=6.0)
    before = kept(clinic)
    trial = running_demonstration(clinic, sid, seed=25)
    clinic.group.kill("api")
    t_kill = time.monotonic()
    clinic.restart("api")
    wait_until(lambda: port_open_in(clinic.hosts.netns("server"), "127.0.0.1", API_PORT), 60,
               "the restarted api to listen", poll_s=0.05, check=clinic.group.check)  # fmt: skip
    listening_s = time.monotonic() - t_kill
    wait_until(lambda: clinic.http.get("/health").status_code == 200, 60, "the restarted api",
               poll_s=0.1, check=clinic.group.check)  # fmt: skip
    back_s = time.monotonic() - t_kill
    after = clinic.get(f"/trials/{trial['trial_id']}")
    assert after["status"] == "aborted" and after["reason"] == "service restarted", after
    wait_until(lambda: clinic.get(f"/devices/{DEVICE}")["state"] == "idle", 30,
               "the device idle (the trial stopped on it)", poll_s=0.1, check=clinic.group.check)  # fmt: skip
    print(f"\napi SIGKILLed mid-trial: restarted, listening {listening_s:.1f} s and answering "
          f"{back_s:.1f} s after the kill; the trial "
          f"{after['status']}/{after['reason']}, stopped on the device")  # fmt: skip
    assert audited_start(clinic, sid)["outcome"] == 201
    next_demonstration_completes(clinic, sid, seed=26)
    assert_intact(clinic, before)


def flows_resumed(clinic, since: float, trial_id: int | None = None, but: str = "") -> dict[str, float]:
    """Seconds from ``since`` (the router listening) until: a new state reached the test (gateway
    -> router -> a client), the REST service sees the device online, the learner is alive; and,
    with ``trial_id``, a state of that trial whose cycle took a fresh command (gateway -> router
    -> assist -> router -> gateway). All watched at once, each timed when first seen: waited one
    after another, a slow learner let the (6 s, ends-on-success) trial finish before its
    commands were looked for, and the test failed in CI although they had resumed."""
    watch, n0 = clinic.watch, clinic.watch.n_states()
    waits = {"state": lambda: watch.n_states() > n0,
             "device online (REST)": lambda: clinic.get(f"/devices/{DEVICE}")["online"],
             "learner alive": lambda: learner_alive(clinic)}  # fmt: skip
    if trial_id is not None:
        waits["command taken"] = lambda: watch.flagged_since(n0, trial_id, _TAKEN)
    out: dict[str, float] = {}

    def all_seen() -> bool:
        for what, ready in waits.items():
            if what not in out and ready():
                out[what] = time.monotonic() - since
        return len(out) == len(waits)

    try:
        wait_until(all_seen, 30, "every flow after the router's restart", poll_s=0.005,
                   check=lambda: clinic.check(but=but))  # fmt: skip
    except TimeoutError as exc:
        missing = sorted(set(waits) - set(out))
        raise TimeoutError(f"{exc}; not seen: {missing}; seen: {out}") from None
    return out


def test_sigkill_of_the_router_mid_trial(clinic, recorded):
    """The edge box's router SIGKILLed mid assisted trial and restarted: every service (all its
    clients) reconnects by itself, states and commands flow again in the same trial, the REST
    trial is not left running, the session runs a new trial."""
    sid = new_session(clinic, duration_s=6.0, model=True)
    before = kept(clinic)
    trial = clinic.post(f"/sessions/{sid}/reproductions", {"person": "patient-1", "assist": True,
                                                           "controller": "fixed", "seed": 27})  # fmt: skip
    number = trial["device_trial_id"]
    wait_until(lambda: (s := clinic.watch.last_state()) and s[2] == number and s[4] & _TAKEN, 10,
               "commands taken in the trial", poll_s=0.01, check=clinic.group.check)  # fmt: skip
    clinic.group.kill("router")
    t_kill = time.monotonic()
    clinic.restart("router")
    t_listen = clinic.wait_router_listening()
    resumed = flows_resumed(clinic, t_listen, trial_id=number)
    rest = ended(clinic, trial["trial_id"], 30)
    print(f"\nrouter SIGKILLed mid-trial, listening again {t_listen - t_kill:.2f} s after the kill; "
          f"after it listened: " + ", ".join(f"{k} {v:.2f} s" for k, v in resumed.items())
          + f"; REST trial {rest['status']}/{rest['reason']}")  # fmt: skip
    assert rest["status"] in ("finished", "aborted"), rest
    assert audited_start(clinic, sid, "reproductions")["outcome"] == 201
    again = ended(clinic, clinic.post(f"/sessions/{sid}/reproductions",
                                      {"person": "patient-1", "assist": True, "seed": 28})["trial_id"], 30)  # fmt: skip
    assert again["status"] == "finished", again
    assert_intact(clinic, before)


def test_router_host_down_and_up(clinic, recorded):
    """The edge box goes down (its interface down, its router and assist SIGKILLed) and comes
    back (interface up, the router, then the assist, started as their units would): the device
    goes offline meanwhile; every flow resumes by itself once the router listens; the restarted
    assist assists the next trial. The figures are printed (the issue's target is 2 s)."""
    before = kept(clinic)
    clinic.hosts.set_link("edge-box", up=False)
    clinic.group.kill("router")
    clinic.group.kill("assist")
    t_down = time.monotonic()
    wait_until(lambda: not clinic.get(f"/devices/{DEVICE}")["online"], 10, "the device offline",
               poll_s=0.05)  # fmt: skip
    offline_s = time.monotonic() - t_down
    clinic.hosts.set_link("edge-box", up=True)
    clinic.restart("router")
    t_listen = clinic.wait_router_listening()
    resumed = flows_resumed(clinic, t_listen, but="assist")
    clinic.restart("assist")
    clinic.wait_assist_model(60)
    assist_s = time.monotonic() - t_listen
    sid = new_session(clinic, duration_s=4.0, model=True)
    trial = clinic.post(f"/sessions/{sid}/reproductions", {"person": "patient-1", "assist": True,
                                                           "controller": "fixed", "seed": 29})  # fmt: skip
    number = trial["device_trial_id"]
    wait_until(lambda: (s := clinic.watch.last_state()) and s[2] == number and s[4] & _TAKEN, 10,
               "commands taken in the next trial", poll_s=0.01, check=clinic.group.check)  # fmt: skip
    rest = ended(clinic, trial["trial_id"], 30)
    print(f"\nedge box down {t_listen - t_down:.2f} s (device offline after {offline_s:.2f} s); "
          f"after the router listened: " + ", ".join(f"{k} {v:.2f} s" for k, v in resumed.items())
          + f"; the restarted assist held the model {assist_s:.1f} s after; next trial "
          f"{rest['status']}")  # fmt: skip
    assert rest["status"] == "finished", rest
    assert_intact(clinic, before)
