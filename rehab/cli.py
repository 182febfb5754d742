"""`rehab` — one console command with a subcommand per job.

Each job lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only when their subcommand runs, so ``rehab --help`` stays instant and a
broken optional piece cannot stop the others from starting.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import dataclass


@dataclass(frozen=True)
class Job:
    """A subcommand: its name, the module that implements it and one line of help."""

    name: str
    module: str
    help: str


# Top-level jobs. Nested groups (``bench``) are listed in GROUPS.
JOBS: tuple[Job, ...] = (
    Job("demo", "rehab.demo", "Run the paper's two experiments end to end and write a report."),
    Job("router", "wire.router_main", "Run a Zenoh router (no zenohd needed) on the configured endpoint."),
    Job("pki", "wire.pki", "Clinic certificates for the bus: init a CA, issue/renew/list service certificates."),
    Job("gateway", "gateway.main", "Run the device gateway: the HD2 bridge or the MuJoCo stand-in, at 1 kHz."),
    Job("assist", "assist.main", "Run the edge assist service: model query + adaptive PID per state sample."),
    Job("learner", "learner.main", "Run the learner service: record trials, fit and version GMM models."),
    Job("api", "clinic.main", "Run the REST session-control service for clinical systems (FastAPI)."),
    Job("simulate", "simulator.cli", "Generate the paper's demonstration sets on the MuJoCo device and fit the model."),
    Job("fit", "learner.fit_cli", "Fit the impedance model on synthetic or saved demonstrations and print it."),
)

GROUPS: dict[str, tuple[str, tuple[Job, ...]]] = {
    "bench": (
        "Benchmarks that print JSON (measured beside a baseline in the same run).",
        (
            Job("model", "learner.bench", "GMR predict/fit timings beside the gmr package."),
            Job("loop", "assist.bench_loop", "State->command round trip over Zenoh beside a plain socket."),
        ),
    ),
}


def _add_job(subparsers: argparse._SubParsersAction, job: Job) -> None:
    parser = subparsers.add_parser(job.name, help=job.help, description=job.help)
    parser.set_defaults(_job=job)
    try:
        module = importlib.import_module(job.module)
    except ImportError as exc:  # keep the rest of the CLI usable
        parser.set_defaults(_import_error=exc)
        return
    module.add_arguments(parser)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """Build the parser; only the module of the subcommand being run is imported."""
    parser = argparse.ArgumentParser(
        prog="rehab",
        description="Learning-from-demonstration assistance for impedance-based rehabilitation tasks.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = [a for a in argv if not a.startswith("-")][:2]
    for job in JOBS:
        if wanted[:1] == [job.name]:
            _add_job(subparsers, job)
        else:
            subparsers.add_parser(job.name, help=job.help).set_defaults(_job=job)
    for group, (group_help, jobs) in GROUPS.items():
        group_parser = subparsers.add_parser(group, help=group_help, description=group_help)
        group_sub = group_parser.add_subparsers(dest="subcommand", metavar="WHAT")
        for job in jobs:
            if wanted == [group, job.name]:
                _add_job(group_sub, job)
            else:
                group_sub.add_parser(job.name, help=job.help).set_defaults(_job=job)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rehab`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    job: Job | None = getattr(args, "_job", None)
    if job is None:
        parser.print_help()
        return 2
    error = getattr(args, "_import_error", None)
    if error is not None:
        print(f"rehab {job.name}: cannot load {job.module}: {error}", file=sys.stderr)
        return 2
    module = importlib.import_module(job.module)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
