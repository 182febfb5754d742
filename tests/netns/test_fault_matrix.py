"""Issue 12's fault matrix, first rows: the system on three hosts (tests/netns/system.py), faults
on the gateway's link (device PC ↔ the router on the edge box) made by the impairment proxy.

Each test asserts its outcome, reads the device's behaviour from the gateway's own 1 kHz record
(``device/<dev>/trial/<n>``, asked with the learner's certificate; the cycles that took a fresh
command are flagged COMMAND_TAKEN) and prints the impairment the proxy really applied (its
counters: bytes held, stalls, the delay each chunk met). Bounds in device time allow the
schedule's catch-up burst, as tests/integration/test_gateway_service.py does. The measured
figures go to docs/FAULTS.md.

Why assistance stops above some delay on the device link: a command is taken only if the state
it answers is at most ``SafetyLimits.max_state_lag`` samples old when it arrives (20 at 1 kHz:
20 ms), and a state's round trip crosses the link twice. So a one-way delay ``d`` withdraws it
once ``2·d + base round trip > 20 ms`` (in samples and, on the gateway's clock, in time):
entirely from ~9 ms (the base round trip through the router and the assist is ~1–3 ms). Below
that, the round trip's tail (load; the proxy's own tail is measured) crosses 20 ms more often
as ``d`` grows and trips the watchdog: on a loaded 2-core host assistance thins out at 7–8 ms
(tests/netns/sweep_delay.py). A command is
held at most ``command_timeout_s`` (12 ms; less if its state goes stale first) and then ramps
out over ``ramp_time_s`` (8 ms).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from gateway.loop import DeadlineSchedule
from gateway.safety import SafetyLimits
from rehab.impairment import Impairment
from rehab.processes import wait_until
from tests.netns.record import assisted_share, final_withdrawal, safety_envelope, withdrawal
from tests.netns.system import DEVICE
from wire.flags import StateFlags
from wire.state_batch import COLUMNS

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(240)]

LIMITS = SafetyLimits()
RATE_HZ = 1000.0
#: last command taken → assist exactly 0, in device time: 12 + 8 ms on the gateway's clock,
#: plus the catch-up burst device time may run ahead by, plus one cycle (the first row that is
#: exactly zero; tests/unit/test_fault_record.py).
ZERO_BOUND_MS = (LIMITS.command_timeout_s + LIMITS.ramp_time_s) * 1e3 \
    + DeadlineSchedule(0.001, 0.0).max_behind_s * 1e3 + 1.0  # fmt: skip
#: the one-way delay on the device link above which no command can be taken (see module doc)
WITHDRAW_ABOVE_MS = LIMITS.max_state_lag / RATE_HZ * 1e3 / 2
MAX_RISE_N = LIMITS.max_rate_n_per_s * LIMITS.max_dt_s  # largest assist increase in one cycle
_STALE = int(StateFlags.COMMAND_STALE)
_FLAGS = COLUMNS.index("flags")
_ASSIST = [COLUMNS.index(f"assist_force_n_{a}") for a in "xyz"]


# -- helpers ---------------------------------------------------------------------------------
def start_direct_trial(clinic, duration_s: float) -> int:
    """An assisted patient trial started on the gateway as the api does (no REST session).

    With the fixed-gain law: these tests are about the path to the hand (is the assist there,
    does it go when it must), and the fixed law assists an impaired patient steadily from the
    start, whereas the default assist-as-needed law leaves a patient alone while inside the
    therapist's band (docs/METHOD.md) — a test of the link must not hang on that."""
    reply = clinic.control("start_trial", {
        "task": "door", "person": "patient-1", "phase": "reproduction", "assist": True, "seed": 5,
        "controller": "fixed", "duration_s": duration_s, "end_on_success": False,
        "session_id": "s-netns"})  # fmt: skip
    return int(reply["trial_id"])


def wait_assisted(clinic, trial_id: int, cycles: int = 200, min_assist_n: float = 0.0,
                  timeout_s: float = 30.0):  # fmt: skip
    """Wait until the device has applied assist in ``trial_id`` for ``cycles`` more cycles, and
    at least ``min_assist_n`` (norm); returns the newest state then (seq, device_time_s,
    trial_id, assist_force_n, flags)."""
    watch = clinic.watch
    first = wait_until(lambda: (s := watch.last_state()) and s[2] == trial_id and any(s[3]) and s,
                       timeout_s, f"assist applied in trial {trial_id}", poll_s=0.01,
                       check=clinic.group.check)  # fmt: skip

    def strong():
        s = watch.last_state()
        return s is not None and s[0] >= first[0] + cycles and np.linalg.norm(s[3]) >= max(
            min_assist_n, 1e-9) and s  # fmt: skip

    return wait_until(strong, timeout_s, f"{cycles} more cycles assisted with >= {min_assist_n} N",
                      poll_s=0.005)  # fmt: skip


def wait_ended(clinic, trial_id: int, timeout_s: float = 30.0, but: str = ""):
    """The trial's end event (a service other than ``but`` dying fails the wait)."""
    return wait_until(lambda: clinic.watch.ended(trial_id), timeout_s, f"trial {trial_id} to end",
                      poll_s=0.05, check=lambda: clinic.check(but=but))  # fmt: skip


def rows_of(clinic, trial_id: int) -> tuple[np.ndarray, dict]:
    record = clinic.record(trial_id)
    assert record.complete, f"trial {trial_id} still running on the device"
    assert list(record.columns) == list(COLUMNS)
    return record.rows(), dict(record.metrics)


def link_report(stats: dict) -> str:
    up, down = stats["up"], stats["down"]
    return (f"up p50 {up['measured']['p50_ms']:.2f} / p99 {up['measured']['p99_ms']:.2f} / max "
            f"{up['measured']['max_ms']:.2f} ms over {up['measured']['chunks']} chunks; down p50 "
            f"{down['measured']['p50_ms']:.2f} / p99 {down['measured']['p99_ms']:.2f} / max "
            f"{down['measured']['max_ms']:.2f} ms over {down['measured']['chunks']} chunks")


def assert_safe(rows: np.ndarray) -> None:
    env = safety_envelope(rows)
    print(f"  envelope: assist <= {env.max_assist_n:.2f} N, |applied| <= {env.max_applied_axis_n:.2f} N "
          f"per axis, assist rise <= {env.max_assist_rise_n:.3f} N/cycle, step <= "
          f"{env.max_assist_step_n:.3f} N")  # fmt: skip
    assert env.within(LIMITS.max_assist_n, min(LIMITS.max_force_n), MAX_RISE_N), env


@pytest.fixture(scope="module")
def rest_session(clinic):
    """A REST session of the door task with the learner's current model adopted (4 s trials)."""
    clinic.post("/therapists", {"therapist_id": "T-801"})
    clinic.post("/patients", {"patient_id": "P-801"})
    session = clinic.post("/sessions", {"task": "door", "patient_id": "P-801", "therapist_id": "T-801",
                                        "device_id": DEVICE, "parameters": {"duration_s": 4.0}})  # fmt: skip
    sid = session["session_id"]
    adopted = clinic.post(f"/sessions/{sid}/model", {"version_id": "current"}, expect=200)
    assert adopted["state"] == "trained", adopted
    return sid


def rest_trial_ended(clinic, trial_id: str, timeout_s: float) -> dict:
    holder: list[dict] = []

    def ended():
        holder.append(clinic.get(f"/trials/{trial_id}"))
        return holder[-1]["status"] != "running"

    wait_until(ended, timeout_s, f"REST trial {trial_id} to end", poll_s=0.25, check=clinic.group.check)
    return holder[-1]


# -- the fault matrix ------------------------------------------------------------------------
def test_partition_of_the_device_link_mid_trial(clinic, rest_session):
    """Partition (the proxy holds every byte both ways) mid assisted trial, for longer than the
    trial: the device zeroes the assist within the bound on its own; its link's lease expires,
    the device goes offline; healed, it reconnects by itself, the REST trial ends device_lost
    (the gateway finished it meanwhile: its end event was lost) and the session runs the next
    assisted trial — nothing restarted."""
    sid = rest_session
    trial = clinic.post(f"/sessions/{sid}/reproductions", {"person": "patient-1", "assist": True,
                                                           "controller": "fixed", "seed": 3})  # fmt: skip
    number = trial["device_trial_id"]
    started = time.monotonic()
    # the newest state across the link before the partition, with a substantial assist
    seen = wait_assisted(clinic, number, min_assist_n=1.0, timeout_s=3.0)
    t_partition = clinic.device_link.partition()
    wait_until(lambda: not clinic.get(f"/devices/{DEVICE}")["online"], 10, "the device offline",
               poll_s=0.1)  # fmt: skip
    offline_after_s = time.monotonic() - t_partition
    # hold the partition until the device's trial is over (4 s from its start, + a margin)
    time.sleep(max(0.0, started + 4.0 + 1.0 - time.monotonic()))
    held = clinic.device_link.stats()
    t_heal = clinic.device_link.heal()
    wait_until(lambda: clinic.get(f"/devices/{DEVICE}")["online"], 15, "the device back online",
               poll_s=0.1)  # fmt: skip
    online_after_s = time.monotonic() - t_heal
    rest = rest_trial_ended(clinic, trial["trial_id"], 30)
    reconciled_after_s = time.monotonic() - t_heal

    rows, metrics = rows_of(clinic, number)
    w = final_withdrawal(rows, after_s=seen[1])
    print(f"\npartition {t_heal - t_partition:.2f} s of the device link: held up "
          f"{held['up']['bytes_partitioned']} B / down {held['down']['bytes_partitioned']} B, "
          f"discarded up {held['up']['bytes_discarded']} B / down {held['down']['bytes_discarded']} B "
          f"(closed by the lease), connections accepted {held['connections_accepted']}; device "
          f"offline after {offline_after_s:.2f} s, online {online_after_s:.2f} s after the heal, "
          f"REST trial {rest['status']}/{rest['reason']} {reconciled_after_s:.2f} s after the heal")
    assert w is not None, "the assist never went (and stayed) to zero after the partition"
    print(f"  assist zero {w.total_ms:.1f} ms (device time) after the last command the device took "
          f"(held {w.hold_ms:.1f} ms, ramp {w.ramp_ms:.1f} ms; bound {ZERO_BOUND_MS:.0f} ms); "
          f"{(w.zero_s - seen[1]) * 1e3:.1f} ms after the newest state the test saw before the "
          f"partition; device end reason {metrics['end_reason']!r}, watchdog trips "
          f"{metrics['watchdog_trips']}")  # fmt: skip
    assert held["up"]["bytes_partitioned"] > 0, "nothing was held: the partition did not bite"
    assert w.taken_flag and w.total_ms <= ZERO_BOUND_MS and w.stays_zero
    assert metrics["end_reason"] in ("timeout", "success")  # the device ended it, with a reason
    assert_safe(rows)
    assert rest["status"] == "aborted" and rest["reason"] == "device_lost", rest
    assert rest["metrics"]["end_reason"] == "device_lost"
    assert clinic.group.dead() == [], "a service died"

    again = clinic.post(f"/sessions/{sid}/reproductions", {"person": "patient-1", "assist": True,
                                                           "controller": "fixed", "seed": 4})  # fmt: skip
    wait_assisted(clinic, again["device_trial_id"])
    done = rest_trial_ended(clinic, again["trial_id"], 30)
    rows, _ = rows_of(clinic, again["device_trial_id"])
    share = assisted_share(rows, from_trial_s=0.3)
    print(f"  next trial after the heal: {done['status']}, assisted {share:.1%} of its cycles")
    assert done["status"] == "finished", done
    assert share > 0.5  # unimpaired again: as assisted as the host's load allows (83–100 %)
    assert_safe(rows)


def test_a_partition_shorter_than_the_lease_is_a_blip(clinic, rest_session):
    """Partition for 0.5 s, under the 1 s lease: the link survives (held bytes arrive in a burst
    at the heal), the device never goes offline. The assist goes to zero within the bound, comes
    back in the same trial once fresh states flow, and the REST trial finishes normally — a blip
    ends nothing (``reconcile_trial`` never even runs: no liveliness was lost)."""
    sid = rest_session
    before = clinic.device_link.stats()
    trial = clinic.post(f"/sessions/{sid}/reproductions", {"person": "patient-1", "assist": True,
                                                           "controller": "fixed", "seed": 6})  # fmt: skip
    number = trial["device_trial_id"]
    seen = wait_assisted(clinic, number, min_assist_n=1.0, timeout_s=3.0)
    t_partition = clinic.device_link.partition()
    online = []
    while time.monotonic() - t_partition < 0.5:  # bounded: 0.5 s, ~5 polls
        online.append(clinic.get(f"/devices/{DEVICE}")["online"])
        time.sleep(0.1)
    clinic.device_link.heal()
    rest = rest_trial_ended(clinic, trial["trial_id"], 30)
    after = clinic.device_link.stats()
    grew = {d: {k: after[d][k] - before[d][k] for k in ("bytes_partitioned", "bytes_discarded")}
            for d in ("up", "down")}  # fmt: skip
    reconnects = after["connections_accepted"] - before["connections_accepted"]
    rows, metrics = rows_of(clinic, number)
    w = withdrawal(rows, after_s=seen[1])
    assert w is not None, "the assist did not go to zero during the partition"
    t = rows[:, COLUMNS.index("device_time_s")]
    back = np.nonzero(rows[:, _ASSIST].any(axis=1) & (t > w.zero_s))[0]
    outage_ms = (t[back[0]] - w.zero_s) * 1e3 if back.size else float("nan")
    print(f"\nblip: partition 0.5 s, held up {grew['up']['bytes_partitioned']} B / down "
          f"{grew['down']['bytes_partitioned']} B, released at the heal (discarded "
          f"{grew['up']['bytes_discarded'] + grew['down']['bytes_discarded']} B), new connections "
          f"{reconnects}; device online throughout: {all(online)}; "
          f"assist zero {w.total_ms:.1f} ms after the last command taken (bound {ZERO_BOUND_MS:.0f} "
          f"ms), back {outage_ms:.0f} ms (device time) later; REST trial {rest['status']}, device "
          f"watchdog trips {metrics['watchdog_trips']}")  # fmt: skip
    assert grew["up"]["bytes_partitioned"] > 0
    assert grew["up"]["bytes_discarded"] == grew["down"]["bytes_discarded"] == 0
    assert all(online) and reconnects == 0  # the same link all along, never lost
    assert w.taken_flag and w.total_ms <= ZERO_BOUND_MS
    assert back.size, "the assist never came back after the heal"
    assert rest["status"] == "finished", rest
    assert metrics["watchdog_trips"] >= 1
    assert_safe(rows)


def test_liveliness_lost_and_healed_before_the_trial_ends_is_a_blip(clinic, rest_session):
    """Partition past the 1 s lease, healed while the device's trial still runs: the device goes
    offline (its session is closed), the gateway runs the trial on, reconnects by itself at the
    heal and goes on publishing the same trial. The REST service judges the loss a BLIP (same
    gateway process — its uptime continues — still running this trial) and keeps the trial,
    which then ends normally: 'finished', nothing left running, the device idle."""
    sid = rest_session
    trial = clinic.post(f"/sessions/{sid}/reproductions", {"person": "patient-1", "assist": True,
                                                           "controller": "fixed", "seed": 7})  # fmt: skip
    number = trial["device_trial_id"]
    seen = wait_assisted(clinic, number, min_assist_n=1.0, timeout_s=3.0)
    t_partition = clinic.device_link.partition()
    wait_until(lambda: not clinic.get(f"/devices/{DEVICE}")["online"], 10, "the device offline",
               poll_s=0.05)  # fmt: skip
    offline_s = time.monotonic() - t_partition
    t_heal = clinic.device_link.heal()
    device = wait_until(lambda: (d := clinic.get(f"/devices/{DEVICE}"))["online"] and d, 10,
                        "the device back online", poll_s=0.05)  # fmt: skip
    online_s = time.monotonic() - t_heal
    during = clinic.get(f"/trials/{trial['trial_id']}")
    rest = rest_trial_ended(clinic, trial["trial_id"], 30)
    rows, metrics = rows_of(clinic, number)
    t = rows[:, COLUMNS.index("device_time_s")]
    w = withdrawal(rows, after_s=seen[1])
    back = np.nonzero(rows[:, _ASSIST].any(axis=1) & (t > (w.zero_s if w else np.inf)))[0]
    idle = wait_until(lambda: (d := clinic.get(f"/devices/{DEVICE}"))["state"] == "idle" and d, 10,
                      "the device idle", poll_s=0.1)  # fmt: skip
    running = [x for x in clinic.get(f"/sessions/{sid}/trials") if x["status"] == "running"]
    print(f"\nliveliness lost and healed mid-trial: partition {t_heal - t_partition:.2f} s, device "
          f"offline after {offline_s:.2f} s, online {online_s:.2f} s after the heal (current "
          f"trial {device['current_trial_id']}); REST trial while back: "
          f"{during['status']}; at its end {rest['status']}/{rest['reason']} (device "
          f"{metrics['end_reason']!r} at {rows[-1, COLUMNS.index('trial_time_s')]:.2f} s); "
          f"assist zero {w.total_ms if w else float('nan'):.1f} ms after the last command, back "
          f"{(t[back[0]] - w.zero_s) if w and back.size else float('nan'):.2f} s later")  # fmt: skip
    assert offline_s >= 0.0 and during["status"] == "running", during
    assert rest["status"] == "finished", rest  # kept (BLIP), ended by its own trial_ended
    assert metrics["end_reason"] in ("timeout", "success")
    assert w is not None and w.taken_flag and w.total_ms <= ZERO_BOUND_MS
    assert back.size, "the assist never came back in the same trial after the heal"
    assert idle["current_trial_id"] is None and not running, (idle, running)
    assert_safe(rows)


@pytest.mark.parametrize("impairment", [
    Impairment(delay_s=0.002),
    Impairment(delay_s=0.005),
    Impairment(delay_s=0.005, jitter_s=0.002),
    # 1 % loss: on TCP a lost segment stalls the stream until it is resent; with ~250 segments
    # a second each way, fast retransmit (three duplicate ACKs) resends within ~15 ms.
    Impairment(delay_s=0.002, stall_rate=0.01, retransmit_s=0.015),
], ids=["2ms", "5ms", "5ms-jitter2ms", "2ms-loss1pct"])  # fmt: skip
def test_delay_on_the_device_link_below_the_limit_keeps_trials_assisted(clinic, impairment):
    """2 and 5 ms each way (5 ± 2 ms with jitter; 2 ms with 1 % of the segments stalled for a
    retransmission) on the gateway's link: the assisted trial completes, assisted (not
    withdrawn: a withdrawn trial is assisted ~0 % of the time), nothing beyond the safety
    limits. How much of it is assisted depends on the host's load — the round trip's tail past
    20 samples trips the watchdog — so it is printed, and only "most of it" is asserted."""
    delay_ms, jitter_ms = impairment.delay_s * 1e3, impairment.jitter_s * 1e3
    clinic.device_link.set_impairment(impairment)
    clinic.device_link.reset_measures()
    before = clinic.device_link.stats()
    number = start_direct_trial(clinic, duration_s=3.0)
    ended = wait_ended(clinic, number)
    stats = clinic.device_link.stats()
    rows, metrics = rows_of(clinic, number)
    share = assisted_share(rows, from_trial_s=0.3)
    stale = int(np.count_nonzero(rows[:, _FLAGS].astype(np.int64) & _STALE))
    stalls = {d: stats[d]["stalls"] - before[d]["stalls"] for d in ("up", "down")}
    print(f"\n{impairment.describe()} on the device link, measured {link_report(stats)}; stalls "
          f"up {stalls['up']} / down {stalls['down']}; trial ended {ended.metrics['end_reason']!r}, "
          f"assisted {share:.1%} of cycles after 0.3 s, watchdog trips {metrics['watchdog_trips']}, "
          f"dropouts {metrics['watchdog_dropouts']}, stale-command cycles {stale}")  # fmt: skip
    assert stats["up"]["measured"]["p50_ms"] >= delay_ms - jitter_ms - 0.1
    assert stats["down"]["measured"]["p50_ms"] >= delay_ms - jitter_ms - 0.1
    if impairment.stall_rate:
        assert stalls["up"] + stalls["down"] > 0, "no segment was stalled: the loss did not bite"
    assert ended.metrics["end_reason"] == "timeout"
    assert share > 0.5
    assert_safe(rows)


def test_delay_above_the_limit_withdraws_assistance(clinic):
    """Assistance is withdrawn from ~9 ms each way (module doc): (a) stepped from 5 to 30 ms
    mid-trial, the assist goes to zero within the bound and stays there — what still arrives
    is refused as stale; (b) a whole trial at 12 ms, just above the limit, is never assisted.

    (b) failed on a loaded host before the state's age was also bounded in time: a gateway
    that skips cycles took commands whose round trip took more than 20 ms but fewer than 20
    samples (49 % of a 12 ms trial assisted, 3.5 % of a 30 ms one; docs/SAFETY.md hazard 15)."""
    print(f"\nwithdrawn above {WITHDRAW_ABOVE_MS:.0f} ms one-way minus half the base round trip "
          f"(max_state_lag {LIMITS.max_state_lag} samples at {RATE_HZ:.0f} Hz, crossed twice)")
    clinic.device_link.set_impairment(Impairment(delay_s=0.005))
    number = start_direct_trial(clinic, duration_s=3.0)
    seen = wait_assisted(clinic, number)
    clinic.device_link.set_impairment(Impairment(delay_s=0.030))
    clinic.device_link.reset_measures()
    wait_ended(clinic, number)
    stats = clinic.device_link.stats()
    rows, metrics = rows_of(clinic, number)
    w = final_withdrawal(rows, after_s=seen[1])
    after = rows[rows[:, COLUMNS.index("device_time_s")] > (w.zero_s if w else np.inf)]
    stale = int(np.count_nonzero(after[:, _FLAGS].astype(np.int64) & _STALE))
    assert w is not None, "the assist was not withdrawn at 30 ms"
    print(f"(a) 5 -> 30 ms mid-trial (measured after the step: {link_report(stats)}): assist zero "
          f"{w.total_ms:.1f} ms after the last command taken (held {w.hold_ms:.1f}, ramp "
          f"{w.ramp_ms:.1f} ms; bound {ZERO_BOUND_MS:.0f} ms), zero for the remaining "
          f"{len(after)} cycles, {stale} of them refusing a stale command; watchdog trips "
          f"{metrics['watchdog_trips']}")  # fmt: skip
    assert w.taken_flag and w.total_ms <= ZERO_BOUND_MS and w.stays_zero
    assert stale > 0, "no command arrived after the step: nothing shows they were refused as stale"
    assert_safe(rows)

    clinic.device_link.set_impairment(Impairment(delay_s=0.012))
    clinic.device_link.reset_measures()
    number = start_direct_trial(clinic, duration_s=1.5)
    ended = wait_ended(clinic, number)
    stats = clinic.device_link.stats()
    rows, metrics = rows_of(clinic, number)
    stale = int(np.count_nonzero(rows[:, _FLAGS].astype(np.int64) & _STALE))
    share = assisted_share(rows)
    print(f"(b) 12 ms (measured {link_report(stats)}): assisted {share:.1%} of "
          f"{len(rows)} cycles, {stale} cycles refused a stale command, ended "
          f"{ended.metrics['end_reason']!r}")  # fmt: skip
    assert share == 0.0 and stale > 0
    assert ended.metrics["end_reason"] == "timeout"
    assert_safe(rows)


def test_sigkill_of_the_assist_mid_trial(clinic):
    """The edge box's assist SIGKILLed mid-trial: the device zeroes the assist within the bound,
    the trial runs on unassisted to its end; the assist restarted, the next trial is assisted."""
    number = start_direct_trial(clinic, duration_s=2.5)
    seen = wait_assisted(clinic, number, min_assist_n=1.0, timeout_s=2.0)
    clinic.group.kill("assist")
    ended = wait_ended(clinic, number, but="assist")
    rows, metrics = rows_of(clinic, number)
    w = final_withdrawal(rows, after_s=seen[1])
    assert w is not None, "the assist never went (and stayed) to zero after the kill"
    print(f"\nassist SIGKILLed: assist zero {w.total_ms:.1f} ms after the last command taken (held "
          f"{w.hold_ms:.1f}, ramp {w.ramp_ms:.1f} ms; bound {ZERO_BOUND_MS:.0f} ms); trial ended "
          f"{ended.metrics['end_reason']!r} after {rows[-1, COLUMNS.index('trial_time_s')]:.2f} s")
    assert w.taken_flag and w.total_ms <= ZERO_BOUND_MS and w.stays_zero
    assert ended.metrics["end_reason"] == "timeout"  # it ran on, unassisted, to its end
    assert_safe(rows)

    t0 = time.monotonic()
    clinic.start_assist()
    clinic.wait_assist_model(60)
    number = start_direct_trial(clinic, duration_s=1.5)
    wait_ended(clinic, number)
    rows, _ = rows_of(clinic, number)
    share = assisted_share(rows, from_trial_s=0.3)
    print(f"  assist back with the door model {time.monotonic() - t0:.1f} s after its restart; next "
          f"trial assisted {share:.1%} of its cycles")
    assert share > 0.5  # as assisted as the host's load allows (95–100 %)
