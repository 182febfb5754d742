"""`rehab` — one console command with a subcommand per job.

Each job lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only when their subcommand runs, so ``rehab --help`` stays instant and a
broken optional piece cannot stop the others from starting.

The services (``settings_file=True``) also take ``--config FILE`` (env ``REHAB_CONFIG``), a
TOML file of their own flags (:mod:`rehab.settings_file`): flag > environment > file > default,
the environment's variables being the network's (``wire.network.NETWORK_ENV_VARS``) and the
job module's own ``ENV_VARS``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from dataclasses import dataclass


@dataclass(frozen=True)
class Job:
    """A subcommand: its name, the module that implements it and one line of help."""

    name: str
    module: str
    help: str
    settings_file: bool = False  # takes --config FILE / REHAB_CONFIG


# Top-level jobs. Nested groups (``bench``) are listed in GROUPS.
JOBS: tuple[Job, ...] = (
    Job("demo", "rehab.demo", "Run the paper's two experiments end to end and write a report."),
    Job("router", "wire.router_main", "Run a Zenoh router (no zenohd needed) on the configured endpoint.",
        settings_file=True),
    Job("pki", "wire.pki", "Clinic certificates for the bus: init a CA, issue/renew/list service certificates."),
    Job("gateway", "gateway.main", "Run the device gateway: the HD2 bridge or the MuJoCo stand-in, at 1 kHz.",
        settings_file=True),
    Job("assist", "assist.main", "Run the edge assist service: model query + adaptive PID per state sample.",
        settings_file=True),
    Job("learner", "learner.main", "Run the learner service: record trials, fit and version GMM models.",
        settings_file=True),
    Job("api", "clinic.main", "Run the REST session-control service for clinical systems (FastAPI).",
        settings_file=True),
    Job("simulate", "simulator.cli", "Generate the paper's demonstration sets on the MuJoCo device and fit the model."),
    Job("fit", "learner.fit_cli", "Fit the impedance model on synthetic or saved demonstrations and print it."),
)

GROUPS: dict[str, tuple[str, tuple[Job, ...]]] = {
    "bench": (
        "Benchmarks that print JSON (measured beside a baseline in the same run).",
        (
            Job("model", "learner.bench", "GMR predict/fit timings beside the gmr package."),
            Job("loop", "rehab.bench_loop", "State->command round trip over Zenoh beside a plain socket."),
            Job("gateway", "rehab.bench_gateway", "The gateway's own 1 kHz loop: CPU per cycle and by stage, beside a bare loop."),
            Job("idle", "rehab.bench_idle", "An idle device's processes at two idle stream rates (CPU in cores)."),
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
    if job.settings_file:
        from rehab.settings_file import add_config_argument

        add_config_argument(parser)
        parser.set_defaults(_job_parser=parser)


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
    if job.settings_file:
        from rehab.settings_file import SettingsFileError

        try:
            args = _with_settings_file(parser, argv, args, module, os.environ)
        except SettingsFileError as exc:
            print(f"rehab {job.name}: {exc}", file=sys.stderr)
            return 2
    return int(module.run(args) or 0)


def job_env_vars(module) -> dict[str, str | tuple[str, ...]]:
    """The variables that hide a settings file's value, by flag ``dest``: the network's and
    the job module's own ``ENV_VARS``."""
    from wire.network import NETWORK_ENV_VARS

    return {**NETWORK_ENV_VARS, **getattr(module, "ENV_VARS", {})}


def _with_settings_file(parser: argparse.ArgumentParser, argv: list[str], args: argparse.Namespace,
                        module, env) -> argparse.Namespace:  # fmt: skip
    """``args`` again with the job's settings file (``--config`` or REHAB_CONFIG) applied."""
    from rehab.settings_file import CONFIG_ENV, load_settings, parse_with_settings

    path = args.config or env.get(CONFIG_ENV)
    if not path:
        return args
    settings = load_settings(path, args._job_parser, env=env, env_vars=job_env_vars(module))
    overridden = ", ".join(f"{key} ({var})" for key, var in settings.overridden.items())
    print(f"settings from {path}" + (f"; the environment overrides {overridden}" if overridden else ""),
          file=sys.stderr, flush=True)  # fmt: skip
    return parse_with_settings(parser, argv, settings, args._job_parser)


if __name__ == "__main__":
    sys.exit(main())
