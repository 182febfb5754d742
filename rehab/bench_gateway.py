"""``rehab bench gateway``: the gateway's own 1 kHz loop and its CPU, beside a bare 1 kHz loop.

    rehab bench gateway [--seconds 10] [--rounds 3] [--task door] [--person patient-1]
    rehab bench gateway --callgrind      # instructions per cycle (valgrind), noise-free

In this process, without zenoh: the real ``GatewayCore`` built by the gateway's own factory
(``gateway.main.build_core_factory``: the MuJoCo stand-in, the same safety limits, 250 Hz
batches) runs an assisted trial (restarted whenever it ends) while a stand-in assist answers
every published batch with a 2 N command naming its last sample, as the real assist would (so
the command path, the watchdog and the rate limit do their ordinary work). The published bytes
are dropped: what zenoh does with them is ``rehab bench loop``'s business. Measured, each
``--rounds`` times, alternating the order so a change of load hits both alike:

* ``scheduled`` — ``gateway.loop.run_loop`` on its absolute 1 kHz deadlines for ``--seconds``:
  the process's CPU per cycle, its share of a core (CPU / wall), late and skipped cycles;
* ``baseline`` — the same ``run_loop`` and ``DeadlineSchedule`` with a cycle that does nothing:
  what waking up 1,000 times a second costs on this host, now;
* ``compute`` — ``cycle()`` back to back (no sleeping) for as many cycles: CPU per cycle;
* ``process`` (``--process``) — the real ``rehab gateway --device sim`` process beside a router
  (plain TCP), idle and unsubscribed: its share of a core, per thread (``/proc``);
* ``stages`` — the same back-to-back cycles with each part timed (device read, task render,
  safety, device apply + step, state publish, trial record and end check; ``rest`` is the loop's
  own bookkeeping): µs per cycle and share. The timers add their own cost, so ``stages`` is a
  separate run (thread CPU time, the timers' own cost measured on a no-op and taken off).

Printed as JSON: per round and the median, the ratios ``scheduled / baseline`` and the loop's
cost above the baseline (``scheduled - baseline``, µs per cycle), and the load average beside
them. Nothing is asserted: the host is shared, read the ratios. ``--callgrind`` runs ``compute``
under ``valgrind --tool=callgrind`` for two cycle counts and reports the difference per cycle
(start-up cancels out): repeatable under any load, for before/after comparisons.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from wire.codec import _new
from wire.messages import ForceCommand
from wire.tasks import TASK_NAMES

RATE_HZ = 1000.0
ASSIST_N = (2.0, 0.0, 0.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=10.0, help="scheduled window per round (default 10)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, each of every measurement (default 3)")
    parser.add_argument("--task", default="door", help=f"task rendered ({', '.join(TASK_NAMES)})")
    parser.add_argument("--person", default="patient-1", help="who holds the handle (default patient-1)")
    parser.add_argument("--process", action="store_true",
                        help="also the real `rehab gateway` process (idle, nobody subscribed) per round, "
                             "beside a real router (plain TCP)")
    parser.add_argument("--callgrind", action="store_true",
                        help="instructions per compute cycle under valgrind instead (slow: minutes)")
    parser.add_argument("--cycles", type=int, default=0, help=argparse.SUPPRESS)  # internal: callgrind child


class _Bench:
    """One real gateway core, the stand-in assist, and a trial kept running."""

    def __init__(self, task: str, person: str) -> None:
        from gateway import main as gateway_main

        parser = argparse.ArgumentParser()
        gateway_main.add_arguments(parser)
        gargs = parser.parse_args(["--device", "sim", "--task", task, "--device-id", "bench-1"])
        factory = gateway_main.build_core_factory(gargs, [])
        self.task_name, self.person = task, person
        self.core = factory(self._answer, lambda message: None)
        self.trials_started = 0
        self._cmd_seq = 0
        self._sender = 4242

    def _answer(self, payload: bytes) -> None:
        """The stand-in assist: a command naming the batch's last sample (it is ``core.seq``)."""
        core, log = self.core, self.core.trials.current
        if log is None:
            return
        self._cmd_seq += 1
        # Built as the decoder builds a received command (wire.codec._new: no re-validation),
        # so the bench measures the loop's handling of a command, not its construction.
        cmd = _new(ForceCommand)
        cmd.__dict__.update(seq=self._cmd_seq, stamp_ns=0, state_seq=core.seq, force_n=ASSIST_N,
                            flags=0, model_version=1, device_id=core.device_id,
                            trial_id=log.trial_id, task=log.params.task, sender=self._sender,
                            hold_s=0.012)  # fmt: skip
        core.slot.offer(cmd)

    def keep_trial(self) -> None:
        """Start a new assisted trial if none runs (applied at the next cycle's start)."""
        if self.core.trials.current is None and self.core.requests.empty():
            self.trials_started += 1
            self.core.submit("start_trial", {
                "task": self.task_name, "person": self.person, "phase": "reproduction",
                "assist": True, "seed": self.trials_started, "session_id": "bench"})  # fmt: skip

    def cycle(self, now_s: float | None = None, late: bool = False) -> None:
        self.keep_trial()
        self.core.cycle(now_s, late)


class _Idle:
    """The baseline's cycle: nothing."""

    def cycle(self, now_s: float | None = None, late: bool = False) -> None:
        pass


def _scheduled(target, seconds: float) -> dict:
    """``run_loop`` on 1 kHz absolute deadlines for ``seconds``: CPU per cycle and core share."""
    from gateway.loop import CycleStats, DeadlineSchedule, run_loop

    stats = CycleStats()
    clock = time.perf_counter
    t0 = clock()
    schedule = DeadlineSchedule(1.0 / RATE_HZ, t0)
    cpu0 = time.process_time()
    run_loop(target, schedule, stats, lambda: clock() - t0 >= seconds, clock=clock)
    cpu, wall = time.process_time() - cpu0, clock() - t0
    # cycles_per_s < 1000 on a loaded host: skipped deadlines lower the share, not the cost
    return {"cycles": stats.cycles, "cpu_us_per_cycle": cpu / stats.cycles * 1e6,
            "core_share": cpu / wall, "cycles_per_s": stats.cycles / wall, "late_cycles": schedule.late_cycles,
            "skipped_cycles": schedule.skipped_cycles}  # fmt: skip


def _compute(bench: _Bench, cycles: int) -> dict:
    """``cycles`` back to back, no sleeping: the work alone."""
    clock = bench.core.clock
    cpu0 = time.process_time()
    for _ in range(cycles):
        bench.cycle(clock())
    cpu = time.process_time() - cpu0
    return {"cycles": cycles, "cpu_us_per_cycle": cpu / cycles * 1e6}


class _Timers:
    """Per-stage CPU totals (ns), by wrapping the bound methods a cycle calls.

    Thread CPU time, not wall time: on a shared host a preempted stage would otherwise count
    the other process's time. Reading it is a syscall, so what one timed call adds is measured
    on a no-op first and taken off: ``inside_ns`` from each stage per call, ``wrapper_ns`` from
    the total per call."""

    STAGES = ("device_read", "task_render", "safety", "device_apply_step", "state_publish",
              "record_and_end_check")  # fmt: skip

    def __init__(self) -> None:
        self.ns = dict.fromkeys(self.STAGES, 0)
        self.calls = dict.fromkeys(self.STAGES, 0)
        self.inside_ns, self.wrapper_ns = self._calibrate()

    def wrap(self, stage: str, fn):
        clock, ns, calls = time.thread_time_ns, self.ns, self.calls

        def timed(*args, **kwargs):
            t = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                ns[stage] += clock() - t
                calls[stage] += 1

        return timed

    def _calibrate(self, n: int = 20000) -> tuple[float, float]:
        def noop():
            pass

        self.ns["_"] = self.calls["_"] = 0
        timed = self.wrap("_", noop)
        t0 = time.thread_time_ns()
        for _ in range(n):
            noop()
        bare = time.thread_time_ns() - t0
        t0 = time.thread_time_ns()
        for _ in range(n):
            timed()
        wrapped = time.thread_time_ns() - t0
        inside = self.ns.pop("_") / n
        del self.calls["_"]
        return inside, max(0.0, (wrapped - bare) / n)

    def per_cycle_us(self, cycles: int) -> dict[str, float]:
        """Each stage's CPU per cycle, µs, the timers' own cost taken off."""
        return {k: max(0.0, v - self.calls[k] * self.inside_ns) / cycles / 1e3 for k, v in self.ns.items()}

    def overhead_us(self, cycles: int) -> float:
        """What the timers added to a cycle, µs."""
        return sum(self.calls.values()) * self.wrapper_ns / cycles / 1e3


def _stages(bench: _Bench, cycles: int) -> dict:
    """Back-to-back cycles with each part timed (a bench of its own: the timers cost)."""
    core, timers = bench.core, _Timers()
    patched = _Patches()
    device = core.device
    patched.wrap(device, "read", timers, "device_read")
    patched.wrap(device, "apply_force", timers, "device_apply_step")
    patched.wrap(device, "step", timers, "device_apply_step")
    patched.wrap(core.safety, "step", timers, "safety")
    patched.wrap(core, "publish_state", timers, "state_publish")
    patched.wrap(core, "_check_end", timers, "record_and_end_check")
    wrapped_task, wrapped_log = None, None
    clock = core.clock
    total0 = time.thread_time_ns()
    try:
        for _ in range(cycles):
            bench.keep_trial()
            core.cycle(clock())
            log = core.trials.current
            if log is not None and log is not wrapped_log:
                # append_packed since the loop packs each row once; append before (the bench
                # measures both sides of that change)
                record = "append_packed" if hasattr(log, "append_packed") else "append"
                patched.wrap(log, record, timers, "record_and_end_check")
                wrapped_log = log
            if core.task is not None and core.task is not wrapped_task:
                core.task = wrapped_task = _TimedTask(core.task, timers)
    finally:
        total = time.thread_time_ns() - total0
        patched.undo()
        if isinstance(core.task, _TimedTask):
            core.task = core.task._task
    total_us = total / cycles / 1e3 - timers.overhead_us(cycles)
    parts = timers.per_cycle_us(cycles)
    parts["rest"] = total_us - sum(parts.values())
    return {"cycles": cycles, "total_us_per_cycle": total_us,
            "us_per_cycle": {k: round(v, 2) for k, v in parts.items()},
            "share": {k: round(v / total_us, 3) for k, v in parts.items()}}  # fmt: skip


class _Patches:
    """Timed stand-ins for an object's methods, undone afterwards (instance attributes only)."""

    def __init__(self) -> None:
        self._undo: list = []

    def wrap(self, obj, name: str, timers: _Timers, stage: str) -> None:
        own = name in vars(obj)
        self._undo.append((obj, name, own, vars(obj).get(name)))
        setattr(obj, name, timers.wrap(stage, getattr(obj, name)))

    def undo(self) -> None:
        for obj, name, own, value in reversed(self._undo):
            if own:
                setattr(obj, name, value)
            else:
                delattr(obj, name)
        self._undo.clear()


class _TimedTask:
    """A task whose ``render`` is timed; everything else is the task's own."""

    def __init__(self, task, timers: _Timers) -> None:
        self._task = task
        self.render = timers.wrap("task_render", task.render)

    def __getattr__(self, name):
        return getattr(self._task, name)


def _round(bench: _Bench, seconds: float, reverse: bool, process: bool) -> dict:
    order = ("gateway", "baseline")[:: -1 if reverse else 1]
    out: dict = {"load_average": os.getloadavg()}
    for name in order:
        out["scheduled" if name == "gateway" else "baseline"] = _scheduled(
            bench if name == "gateway" else _Idle(), seconds)
    if process:
        out["process"] = _process(seconds, bench.task_name)
    cycles = max(1000, int(seconds * RATE_HZ))
    out["compute"] = _compute(bench, cycles)
    out["stages"] = _stages(bench, cycles)
    s, b = out["scheduled"]["cpu_us_per_cycle"], out["baseline"]["cpu_us_per_cycle"]
    out["scheduled_vs_baseline"] = s / b
    out["above_baseline_us_per_cycle"] = s - b
    return out


def _median(rounds: list[dict], *path: str) -> float:
    values = []
    for r in rounds:
        v = r
        for key in path:
            v = v[key]
        values.append(v)
    return statistics.median(values)


def _summary(rounds: list[dict]) -> dict:
    stage_names = rounds[0]["stages"]["us_per_cycle"]
    return {
        "gateway_cpu_us_per_cycle": _median(rounds, "scheduled", "cpu_us_per_cycle"),
        "gateway_core_share": _median(rounds, "scheduled", "core_share"),
        "baseline_cpu_us_per_cycle": _median(rounds, "baseline", "cpu_us_per_cycle"),
        "baseline_core_share": _median(rounds, "baseline", "core_share"),
        "scheduled_vs_baseline": _median(rounds, "scheduled_vs_baseline"),
        "above_baseline_us_per_cycle": _median(rounds, "above_baseline_us_per_cycle"),
        "compute_cpu_us_per_cycle": _median(rounds, "compute", "cpu_us_per_cycle"),
        "stage_us_per_cycle": {k: round(_median(rounds, "stages", "us_per_cycle", k), 2) for k in stage_names},
        "stage_share": {k: round(_median(rounds, "stages", "share", k), 3) for k in stage_names},
        **({"process_core_share": _median(rounds, "process", "core_share"),
            "process_cpu_us_per_cycle": _median(rounds, "process", "cpu_us_per_cycle")}
           if "process" in rounds[0] else {}),
    }


# -- the real process -------------------------------------------------------------------------
def _thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) per thread name of process ``pid`` (``/proc/<pid>/task``)."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for task_dir in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task_dir / "comm").read_text().strip()
            stat = (task_dir / "stat").read_bytes().decode(errors="replace")
        except OSError:  # the thread ended meanwhile
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # the name may hold spaces
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _process(seconds: float, task: str) -> dict:
    """``rehab gateway --device sim`` as a process beside a router, idle (no trial, nobody
    subscribed to its states): its CPU per 1 kHz cycle, its share of a core, per thread."""
    from rehab.processes import ProcessGroup, cpu_seconds, free_port, port_open, wait_until

    with tempfile.TemporaryDirectory(prefix="bench-gw-") as tmp, \
            ProcessGroup(tmp, env={"REHAB_INSECURE": "1"}) as group:  # fmt: skip
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        group.start("router", "router", "--listen", endpoint)
        wait_until(lambda: port_open(port), 30, "the router", check=group.check)
        gateway = group.start("gateway", "gateway", "--device", "sim", "--task", task, "--connect", endpoint)
        wait_until(lambda: "running" in gateway.log_tail(), 60, "the gateway", check=group.check)
        time.sleep(2.0)  # warm-up: the loop's first cycles, zenoh's connection
        pid = gateway.popen.pid
        cpu0, threads0, t0 = cpu_seconds(pid), _thread_cpu(pid), time.monotonic()
        time.sleep(seconds)
        cpu1, threads1, wall = cpu_seconds(pid), _thread_cpu(pid), time.monotonic() - t0
        group.check()
    share = (cpu1 - cpu0) / wall
    threads = {name: round((threads1[name] - threads0.get(name, 0.0)) / wall, 4)
               for name in threads1 if threads1[name] > threads0.get(name, 0.0)}  # fmt: skip
    return {"core_share": share, "cpu_us_per_cycle": share / RATE_HZ * 1e6,
            "thread_core_share": dict(sorted(threads.items(), key=lambda kv: -kv[1]))}


# -- callgrind: instructions per cycle ---------------------------------------------------------
def _callgrind(args: argparse.Namespace) -> dict:
    if shutil.which("valgrind") is None:
        raise SystemExit("rehab bench gateway --callgrind: valgrind is not installed")
    counts = {}
    with tempfile.TemporaryDirectory(prefix="bench-gw-") as tmp:
        for cycles in (1000, 3000):
            out = Path(tmp) / f"cg.{cycles}"
            cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable, "-m",
                   "rehab.bench_gateway", "--task", args.task, "--person", args.person, "--cycles", str(cycles)]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
            found = re.search(r"Collected : (\d+)", done.stderr)
            if done.returncode != 0 or not found:
                raise SystemExit(f"callgrind failed ({done.returncode}): {done.stderr[-2000:]}")
            counts[cycles] = int(found.group(1))
    per_cycle = (counts[3000] - counts[1000]) / 2000
    return {"instructions_per_cycle": round(per_cycle), "instructions": counts,
            "method": "valgrind --tool=callgrind on `compute`, (Ir(3000 cycles) - Ir(1000)) / 2000"}


def _child(args: argparse.Namespace) -> int:
    """Under valgrind: warm up, then ``--cycles`` compute cycles (the difference is the cost)."""
    bench = _Bench(args.task, args.person)
    _compute(bench, 200)
    _compute(bench, args.cycles)
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry point of ``rehab bench gateway``."""
    if args.cycles:
        return _child(args)
    if args.callgrind:
        report = {"task": args.task, "person": args.person, **_callgrind(args)}
        print(json.dumps(report, indent=2))
        return 0
    bench = _Bench(args.task, args.person)
    _compute(bench, 500)  # warm-up: imports, first trial, caches
    rounds = [_round(bench, args.seconds, bool(i % 2), args.process) for i in range(args.rounds)]
    report = {"task": args.task, "person": args.person, "seconds": args.seconds, "rate_hz": RATE_HZ,
              "median": _summary(rounds), "rounds": rounds, "trials_started": bench.trials_started,
              "load_average_end": os.getloadavg()}  # fmt: skip
    print(json.dumps(report, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m rehab.bench_gateway``."""
    parser = argparse.ArgumentParser(prog="rehab bench gateway", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
