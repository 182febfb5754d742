"""`rehab demo`: the paper's two experiments end to end on the real topology, with a report.

Starts a Zenoh router, one simulated HD2 gateway and one assist service per task (the door and
the cake run side by side on two devices), the learner and the REST service as separate
processes on loopback, then drives everything through the REST API as a clinical system would:
therapist demonstrations, training and promotion of a model per task, patients unassisted and
assisted, a healthy control, an impairment sweep and a fixed-gain comparison. Writes
``report.json``, figures and ``summary.md`` into the run folder and stops every process on the
way out — also on Ctrl-C, or when one of them dies (it then says which and why).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from rehab.clinic_client import ApiError, ClinicClient
from rehab.processes import DEVICE_PATH_NICE, ProcessGroup, ServiceDied, free_port, wait_until
from rehab.report import figure_force_position, figure_model, figure_reproduction, task_claims, trial_entry, write_report
from wire.tasks import DEFAULT_CONTROLLER, FIXED_GAIN_CONTROLLER, TASKS

THERAPIST = "T-001"
PATIENT_IDS = {"patient-1": "P-001", "patient-2": "P-002", "healthy": "P-003", "sweep": "P-010"}
# Seconds of real time a trial takes at most (the task's time limit) — for "time left".
TRIAL_SECONDS = {name: spec.time_limit_s for name, spec in TASKS.items()}


@dataclass(frozen=True)
class TaskPlan:
    """What one experiment runs."""

    task: str
    demonstrations: int
    sweep: tuple[float, ...]
    fixed_gain_comparison: bool = True

    @property
    def n_trials(self) -> int:
        patients = 2 * (2 + int(self.fixed_gain_comparison))
        return self.demonstrations + patients + 1 + len(self.sweep)


PLANS = {
    "full": (TaskPlan("door", 5, (0.0, 0.25, 0.5, 0.75)), TaskPlan("cake", 25, (0.0, 0.25, 0.5, 0.75))),
    # The quick sweep spans the range (0 and 0.75) so its trend is not lost in run-to-run noise.
    "quick": (TaskPlan("door", 3, (0.0, 0.75)), TaskPlan("cake", 4, (0.0, 0.75))),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="fewer trials: for trying it out and for tests")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default runs/<timestamp>)")
    parser.add_argument("--tasks", default="door,cake", help="comma-separated subset of door,cake")
    parser.add_argument("--seed", type=int, default=1, help="base seed of the simulated people")
    parser.add_argument("--insecure", action="store_true",
                        help="run the bus on plain TCP without TLS or access control (warns); by "
                             "default a throwaway clinic CA in the run folder secures every link")
    parser.add_argument("--device-links", action="store_true",
                        help="each gateway listens for its own assist on a direct mTLS link "
                             "(--assist-listen / --gateway-connect; secure runs only), the router "
                             "keeping the rest; by default state and commands go through the router")
    parser.add_argument("--device-nice", type=int, default=DEVICE_PATH_NICE, metavar="N",
                        help="niceness of the device path (router, gateways, assists), as the clinic's "
                             f"systemd units run them (default {DEVICE_PATH_NICE}; needs root or "
                             "CAP_SYS_NICE, else they run at the ordinary priority and report.json "
                             "says so; 0: ordinary)")


class Progress:
    """Prints what is happening, which trial, and an estimate of the time left (thread-safe)."""

    def __init__(self, plans: list[TaskPlan]):
        self.left = {p.task: p.n_trials * TRIAL_SECONDS[p.task] for p in plans}
        self.lock = threading.Lock()
        self.started = time.monotonic()

    def say(self, task: str, message: str, spent_s: float = 0.0) -> None:
        with self.lock:
            self.left[task] = max(0.0, self.left[task] - spent_s)
            remaining = max(self.left.values()) if self.left else 0.0
            elapsed = time.monotonic() - self.started
            print(f"[{elapsed:6.0f} s | ~{remaining / 60:4.1f} min left] {task:4s} {message}", flush=True)


@dataclass
class Experiment:
    """The state of one task's experiment while it runs."""

    plan: TaskPlan
    device_id: str
    seed: int
    model: dict = field(default_factory=dict)
    profile: dict = field(default_factory=dict)
    demos: list[dict] = field(default_factory=list)
    trials: list[tuple[dict, dict]] = field(default_factory=list)
    sweep: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


#: The 409s a trial's start is retried on: a service still coming up, and an assist still
#: preparing the model just promoted (the REST service waits 3 s for it; on a loaded box the
#: fetch, signature check and compile of a K = 7 model took longer, and the demo failed).
_NOT_READY_YET = ("online", "promote the session's version first")


def _start(start, group: ProcessGroup, patience_s: float = 60.0) -> dict:
    """Start a trial; while a service it needs is not ready yet (:data:`_NOT_READY_YET`), retry."""
    deadline = time.monotonic() + patience_s
    while True:
        try:
            return start()
        except ApiError as exc:
            waiting = exc.status == 409 and any(why in str(exc.detail) for why in _NOT_READY_YET)
            if not waiting or time.monotonic() > deadline:
                raise
            group.check()
            time.sleep(0.5)


def _run_trial(client: ClinicClient, exp: Experiment, progress: Progress, group: ProcessGroup, start, label: str) -> dict:
    task = exp.plan.task
    began = time.monotonic()
    trial = _start(start, group)
    progress.say(task, f"{label}: running (trial {trial['trial_id']})")
    done = client.wait_trial(trial["trial_id"], timeout_s=TRIAL_SECONDS[task] * 6 + 60, check=group.check)
    m = done.get("metrics") or {}
    progress.say(task, f"{label}: {done['status']}, completed={m.get('completed')} "
                       f"({time.monotonic() - began:.0f} s)", TRIAL_SECONDS[task])
    return done


def _samples(client: ClinicClient, trial: dict, patience_s: float = 20.0) -> dict:
    """The trial's time series; the learner may still be storing (or repairing) the recording
    for a moment after the trial ends, so a 404/409 is retried for ``patience_s``."""
    deadline = time.monotonic() + patience_s
    while True:
        try:
            return client.trial_samples(trial["trial_id"], rate_hz=100.0)
        except ApiError as exc:
            if exc.status not in (404, 409) or time.monotonic() > deadline:
                return {"error": str(exc)}
            time.sleep(0.5)


def run_experiment(client: ClinicClient, exp: Experiment, progress: Progress, group: ProcessGroup) -> None:
    """Demonstrate, train and promote, then reproduce — all through the REST API."""
    plan, task = exp.plan, exp.plan.task
    seed = exp.seed
    demo_session = client.create_session(task, PATIENT_IDS["patient-1"], THERAPIST, exp.device_id)
    progress.say(task, f"demonstration phase: {plan.demonstrations} therapist trials (session {demo_session['session_id']})")
    demo_trials = []
    for i in range(plan.demonstrations):
        trial = _run_trial(client, exp, progress, group,
                           lambda i=i: client.start_demonstration(demo_session["session_id"], seed=seed * 1000 + i),
                           f"demonstration {i + 1}/{plan.demonstrations}")
        demo_trials.append(trial)
    exp.demos = [s for s in (_samples(client, t) for t in demo_trials) if "error" not in s]
    progress.say(task, "training the model (K by held-out demonstrations) and promoting it")
    job = client.train(demo_session["session_id"], promote=True)
    job = client.wait_job(job["job_id"], timeout_s=120, check=group.check)
    if job["state"] != "succeeded":
        raise RuntimeError(f"{task}: training failed: {job.get('error') or job}")
    version_id = job["model_version"]
    versions = client.model_versions(task)
    exp.model = next((v for v in versions["versions"] if v["version_id"] == version_id), {"version_id": version_id})
    exp.model["n_demonstrations"] = len(demo_trials)
    try:
        exp.profile = client.model_profile(task, version_id)
    except ApiError as exc:
        raise RuntimeError(f"{task}: cannot read what the model learnt: {exc}") from None
    progress.say(task, f"model {version_id[:12]} current: K = {exp.model.get('n_components')}")

    def reproduce(session_id: str, person: str, assist: bool, impairment=None, controller=None, k=0) -> None:
        label = f"{person}{'' if impairment is None else f' impairment {impairment:.2f}'} " \
                f"{'assisted' if assist else 'unassisted'}{' (fixed gains)' if controller == FIXED_GAIN_CONTROLLER else ''}"
        trial = _run_trial(client, exp, progress, group,
                           lambda: client.start_reproduction(session_id, person if impairment is None else "patient-1",
                                                             assist, impairment, seed=seed * 1000 + 500 + k,
                                                             controller=controller), label)
        samples = _samples(client, trial)
        entry = trial_entry(person, assist, trial, None if "error" in samples else samples, exp.profile,
                            impairment, controller or DEFAULT_CONTROLLER)
        exp.trials.append((entry, None if "error" in samples else samples))

    k = 0
    for person in ("patient-1", "patient-2"):
        session = demo_session if person == "patient-1" else client.create_session(
            task, PATIENT_IDS[person], THERAPIST, exp.device_id)
        if session is not demo_session:
            client.adopt_model(session["session_id"], version_id)
        progress.say(task, f"reproduction phase: {person}")
        reproduce(session["session_id"], person, False, k=k); k += 1
        reproduce(session["session_id"], person, True, k=k)
        if plan.fixed_gain_comparison:
            try:  # the same person, seed and model as the adaptive trial: only the law differs
                reproduce(session["session_id"], person, True, controller=FIXED_GAIN_CONTROLLER, k=k)
            except ApiError as exc:
                exp.notes.append(f"fixed-gain comparison unavailable: {exc}")
        k += 1
        client.complete(session["session_id"])
    healthy = client.create_session(task, PATIENT_IDS["healthy"], THERAPIST, exp.device_id)
    client.adopt_model(healthy["session_id"], version_id)
    reproduce(healthy["session_id"], "healthy", True, k=k); k += 1
    client.complete(healthy["session_id"])
    sweep = client.create_session(task, PATIENT_IDS["sweep"], THERAPIST, exp.device_id)
    client.adopt_model(sweep["session_id"], version_id)
    for level in plan.sweep:
        reproduce(sweep["session_id"], f"impairment-{level:.2f}", True, impairment=level, k=k); k += 1
        entry = exp.trials[-1][0]
        exp.sweep.append({"impairment": level, "completed": entry["completed"], "mean_assist_n": entry["mean_assist_n"],
                          "peak_assist_n": entry["peak_assist_n"], "patient_share": entry["patient_share"]})
    client.complete(sweep["session_id"])


def _admin_token(db: Path, log_dir: Path) -> str:
    out = subprocess.run([sys.executable, "-m", "rehab.cli", "api", "create-admin-token", "--db", str(db),
                          "--label", "demo"], capture_output=True, text=True, timeout=60)
    (log_dir / "create-admin-token.log").write_text(out.stdout[-2000:] + out.stderr[-2000:])
    if out.returncode != 0:
        raise RuntimeError(f"cannot create the admin token: {out.stderr.strip() or out.stdout.strip()}")
    return out.stdout.strip().splitlines()[0].strip()


def start_topology(group: ProcessGroup, run_dir: Path, plans: list[TaskPlan], min_demos: int,
                   device_links: bool = False, device_nice: int = 0) -> tuple[str, str]:  # fmt: skip
    """Router, one gateway + assist per task, learner, API; returns (api url, admin token).

    With the group's credentials every link is mTLS and the router enforces the access control;
    without them (``--insecure``) it is plain TCP. ``device_links`` (secure runs only): each
    gateway listens for its assist on a direct link, which takes the router off the 1 kHz
    device's state/command loop (``rehab bench loop --link router,p2p`` measures both).
    ``device_nice``: the router, gateways and assists start at that niceness (the clinic's units'
    ``Nice=``); the learner and the REST service at the ordinary one."""
    creds = group.credentials
    endpoint = creds.endpoint(free_port()) if creds is not None else f"tcp/127.0.0.1:{free_port()}"
    api_port = free_port()
    db = run_dir / "clinic.sqlite3"
    group.start("router", "router", "--listen", endpoint, *(creds.router_args() if creds else ()),
                nice=device_nice)
    for plan in plans:
        device = f"hd2-{plan.task}"
        link = creds.endpoint(free_port()) if creds is not None and device_links else None
        group.start(f"gateway-{plan.task}", "gateway", "--device", "sim", "--device-id", device, "--task", plan.task,
                    "--connect", endpoint, *(("--assist-listen", link) if link else ()), nice=device_nice)
        group.start(f"assist-{plan.task}", "assist", "--device-id", device, "--connect", endpoint,
                    *(("--gateway-connect", link) if link else ()), nice=device_nice)
    group.start("learner", "learner", "--data", str(run_dir / "learner"), "--connect", endpoint)
    token = _admin_token(db, group.log_dir)
    group.start("api", "api", "--host", "127.0.0.1", "--port", str(api_port), "--db", str(db),
                "--min-demonstrations", str(min_demos), "--connect", endpoint)
    url = f"http://127.0.0.1:{api_port}"
    probe = ClinicClient(url, token, timeout_s=5)
    try:
        wait_until(lambda: probe.health() is not None, 60, "the REST service", poll_s=0.2, check=group.check)
        wanted = {f"hd2-{p.task}" for p in plans}
        wait_until(lambda: wanted <= {d["device_id"] for d in probe.devices() if d["online"]}, 60,
                   f"devices {sorted(wanted)} online", poll_s=0.3, check=group.check)
        # The model registry answers through the learner: once it does, recordings will be kept.
        wait_until(lambda: probe.model_versions(plans[0].task) is not None, 60, "the learner service",
                   poll_s=0.3, check=group.check)
    finally:
        probe.close()
    return url, token


def run(args: argparse.Namespace) -> int:
    variant = "quick" if args.quick else "full"
    wanted = [t.strip() for t in args.tasks.split(",") if t.strip()]
    plans = [p for p in PLANS[variant] if p.task in wanted]
    if not plans or len(plans) != len(wanted):
        print(f"rehab demo: --tasks must name door and/or cake; got {args.tasks!r}", file=sys.stderr)
        return 2
    started_at = datetime.now(timezone.utc)
    run_dir = args.out or Path("runs") / started_at.strftime("%Y%m%d-%H%M%S")
    if run_dir.exists() and any(run_dir.iterdir()):
        # A run folder is one run's evidence (its database, recordings, CA and report): a second
        # run on top would mix two runs' records, and fails later anyway (an admin token exists).
        print(f"rehab demo: run folder {run_dir} is not empty (an earlier run?); "
              "give --out a new or empty folder", file=sys.stderr)
        return 2
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"rehab demo ({variant}): run folder {run_dir}", flush=True)
    if args.insecure:
        credentials, env = None, {"REHAB_INSECURE": "1"}
    else:
        from rehab.run_credentials import RunCredentials

        credentials, env = RunCredentials(run_dir / "pki", [f"hd2-{p.task}" for p in plans]), None
    group = ProcessGroup(run_dir / "logs", env=env, credentials=credentials)
    progress = Progress(plans)
    experiments = [Experiment(p, f"hd2-{p.task}", args.seed + i) for i, p in enumerate(plans)]
    failures: list[str] = []
    # Off by default: with the links, cake patient-2's adaptive trial failed to complete in 2 of
    # 2 quick demos at load ~10 (through the router: completed in 2 of 2); not yet understood.
    links = credentials is not None and args.device_links  # the direct links need TLS
    host = {"cpus": os.cpu_count(), "loadavg_start": list(os.getloadavg()),
            "device_path_nice": {"asked": args.device_nice, "granted": {}}}
    t0 = time.monotonic()
    try:
        progress.say(plans[0].task, "starting router, gateways, assist services, learner and REST service")
        url, token = start_topology(group, run_dir, plans, min(p.demonstrations for p in plans), links,
                                    args.device_nice)
        host["device_path_nice"]["granted"] = {
            name: proc.nice() for name, proc in group.services.items()
            if name == "router" or name.startswith(("gateway-", "assist-"))}
        bus = "plain TCP (--insecure)" if credentials is None else f"mTLS + access control, CA in {credentials.directory}"
        if credentials is not None:
            bus += "; each device's state and commands " + ("on its direct link" if links else "through the router")
        progress.say(plans[0].task, f"all services up; REST at {url}; bus: {bus}")

        def drive(exp: Experiment) -> None:
            client = ClinicClient(url, token)
            try:
                run_experiment(client, exp, progress, group)
            except Exception as exc:  # reported below; the other experiment goes on
                failures.append(f"{exp.plan.task}: {type(exc).__name__}: {exc}")
            finally:
                client.close()

        setup = ClinicClient(url, token)
        try:  # the people, by pseudonym only (the API refuses names)
            setup.ensure_therapist(THERAPIST)
            for patient_id in PATIENT_IDS.values():
                setup.ensure_patient(patient_id)
        finally:
            setup.close()
        threads = [threading.Thread(target=drive, args=(e,), name=e.plan.task, daemon=True) for e in experiments]
        for th in threads:
            th.start()
        for th in threads:
            while th.is_alive():
                th.join(0.5)
    except KeyboardInterrupt:
        print("\nrehab demo: interrupted; stopping every service", file=sys.stderr)
        failures.append("interrupted")
    except (ServiceDied, TimeoutError, RuntimeError, ApiError) as exc:
        failures.append(str(exc))
    finally:
        dead = group.dead()
        codes = group.stop_all()
    for proc in dead:
        failures.append(proc.describe_exit())
    bus = {"secure": credentials is not None, "transport": "tls" if credentials is not None else "tcp",
           "access_control": credentials is not None,
           "ca": str(credentials.directory) if credentials is not None else None,
           "device_links": links}
    host["loadavg_end"] = list(os.getloadavg())
    report = build_report(experiments, run_dir, variant, started_at, time.monotonic() - t0, failures, bus, host)
    print_summary(report)
    print(f"\nrun folder: {run_dir} (report.json, summary.md, figures, logs/); services stopped: {codes}")
    if failures:
        print("rehab demo: FAILED:\n  " + "\n  ".join(failures), file=sys.stderr)
        return 1
    return 0


def build_report(experiments: list[Experiment], run_dir: Path, variant: str, started_at, elapsed_s: float,
                 failures: list[str], bus: dict | None = None, host: dict | None = None) -> dict:
    tasks = {}
    for exp in experiments:
        entries = [e for e, _ in exp.trials]
        figures = []
        if exp.profile:
            for name, draw in (
                (f"fig2_{exp.plan.task}_model.png", lambda p: figure_model(
                    exp.plan.task, exp.profile, exp.demos, p, (exp.model.get("metadata") or {}).get("selection"))),
                (f"fig_{exp.plan.task}_reproduction.png", lambda p: figure_reproduction(exp.plan.task, exp.profile, exp.trials, p)),
                (f"fig_{exp.plan.task}_force_position.png",
                 lambda p: figure_force_position(exp.plan.task, exp.demos, exp.trials, list(exp.profile["axes"]), p)),
            ):
                try:
                    draw(run_dir / name)
                    figures.append(name)
                except Exception as exc:  # a figure must never cost the report
                    exp.notes.append(f"figure {name} failed: {exc}")
        tasks[exp.plan.task] = {
            "device_id": exp.device_id,
            "model": {k: exp.model.get(k) for k in ("version_id", "n_components", "n_demonstrations", "metadata")},
            "model_version": exp.model.get("version_id"), "n_components": exp.model.get("n_components"),
            "trials": entries, "impairment_sweep": exp.sweep, "claims": task_claims(entries, exp.sweep),
            "figures": figures, "notes": exp.notes,
        }
    report = {"variant": variant, "started_at": started_at.isoformat(), "elapsed_s": elapsed_s,
              "failures": failures, "bus": bus or {}, "host": host or {}, "tasks": tasks}
    write_report(report, run_dir)
    return report


def print_summary(report: dict) -> None:
    print("\n=== summary ===")
    for task, body in report["tasks"].items():
        print(f"\n{task}: model {str(body.get('model_version'))[:12]} K={body.get('n_components')}")
        print(f"  {'person':22s} {'assist':8s} {'done':5s} {'rmse':>6s} {'inband':>6s} {'assist':>7s} {'peak':>6s} {'share':>6s}")
        for t in body["trials"]:
            def f(v, d=2):
                return "   –  " if v is None else f"{v:6.{d}f}"
            who = t["person"]
            mode = (FIXED_GAIN_CONTROLLER if t.get("controller") == FIXED_GAIN_CONTROLLER else "yes") if t["assist"] else "no"
            print(f"  {who:22s} {mode:8s} {'yes' if t['completed'] else 'no':5s} {f(t['force_rmse_n'])} "
                  f"{f(t['in_band_fraction'])} {f(t['mean_assist_n']):>7s} {f(t['peak_assist_n'])} {f(t['patient_share'])}")
        for name, claim in body["claims"].items():
            print(f"  claim {name}: {'holds' if claim['holds'] else 'DOES NOT HOLD'}")
