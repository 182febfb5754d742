"""``rehab api`` — run the REST session-control service (uvicorn), or create the first admin token.

    rehab api [--host H] [--port P] [--db PATH] [--connect tcp/127.0.0.1:7447 ...] [--fake-bus]
    rehab api create-admin-token [--db PATH] [--label L] [--lifetime-h H] [--force]

Without ``--fake-bus`` the service talks to the devices, the learner and the assist over Zenoh
(:class:`clinic.zenoh_bus.ZenohBus`) with the shared network flags (``--connect``, ``--mode``,
``--prefix``...; env ``REHAB_ZENOH_*``).
"""

from __future__ import annotations

import argparse
import signal
import sys

from clinic.config import Settings, SettingsError
from clinic.db import Database, DatabaseError
from clinic.repositories import TokenRepo
from clinic.security import DEFAULT_TOKEN_LIFETIME_S, active_tokens, expiry_after, mint_token
from clinic.service import utc_now
from wire.errors import InvalidSettingsError
from wire.network import add_network_arguments

__all__ = ["add_arguments", "run", "create_admin_token"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", nargs="?", choices=("serve", "create-admin-token"), default="serve",
                        help="serve (default) or create-admin-token (prints the token once)")
    parser.add_argument("--create-admin-token", dest="create_admin_token", action="store_true",
                        help="same as the create-admin-token action")
    parser.add_argument("--host", help="bind address (env REHAB_API_HOST; default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (env REHAB_API_PORT; default 8080)")
    parser.add_argument("--db", help="SQLite file (env REHAB_API_DB; default rehab-clinic.sqlite3)")
    parser.add_argument("--allow-remote", action="store_true", default=None,
                        help="allow a non-loopback bind address (put TLS in front)")
    parser.add_argument("--min-demonstrations", type=int, help="demonstrations needed to train")
    parser.add_argument("--fake-bus", action="store_true",
                        help="use the in-memory FakeBus test double instead of Zenoh (no devices!)")
    parser.add_argument("--fake-devices", default="sim-1", help="device ids of the FakeBus, comma-separated")
    parser.add_argument("--label", default="first admin", help="label of the created admin token")
    parser.add_argument("--force", action="store_true",
                        help="create an admin token even though an active one exists")
    parser.add_argument("--lifetime-h", dest="lifetime_h", type=float,
                        help="lifetime of created tokens, hours (env REHAB_API_TOKEN_LIFETIME_H; "
                             "default 12, one clinical shift; at most 2160)")
    add_network_arguments(parser)


def create_admin_token(db_path: str, label: str = "first admin", force: bool = False,
                       lifetime_s: float = DEFAULT_TOKEN_LIFETIME_S) -> str:
    """Create an admin token in the database at ``db_path``; returns the token (shown once).

    It expires after ``lifetime_s`` like every token: once it has, running this again (no
    ``--force`` needed) is how an admin gets back in.
    """
    db = Database(db_path)
    db.migrate()
    now = utc_now()
    expires_at = expiry_after(now, lifetime_s)
    with db.transaction() as conn:
        repo = TokenRepo(conn)
        if active_tokens(repo.with_role("admin"), now) and not force:
            raise SettingsError("an active admin token exists already; create further tokens with "
                                "POST /tokens, or pass --force to recover a lost one")
        new = mint_token()
        repo.add(new.token_id, "admin", label, new.salt, new.hash, now, "cli", expires_at)
    db.close()
    return new.token


def _bus(args, settings: Settings):
    if args.fake_bus:
        from clinic.fake_bus import FakeBus
        return FakeBus([d for d in args.fake_devices.split(",") if d], auto_finish_s=2.0)
    try:
        from clinic.zenoh_bus import ZenohBus
    except ImportError as exc:
        raise SettingsError(f"the Zenoh bus is not available ({exc}); use --fake-bus to try the "
                            "API without devices") from None
    try:
        return ZenohBus.from_args(args, timeout_s=settings.bus_timeout_s)
    except InvalidSettingsError as exc:
        raise SettingsError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    try:
        settings = Settings.from_env(host=args.host, port=args.port, db=args.db,
                                     allow_remote=args.allow_remote,
                                     min_demonstrations=args.min_demonstrations,
                                     token_lifetime_h=args.lifetime_h).validated()
        if args.create_admin_token or args.action == "create-admin-token":
            token = create_admin_token(settings.db, args.label, args.force,
                                       settings.token_lifetime_h * 3600.0)
            print(token)
            print(f"Store this token now: it is not shown again (only its hash is kept). It "
                  f"expires in {settings.token_lifetime_h:g} h.", file=sys.stderr)
            return 0
        import uvicorn

        from clinic.app import create_app

        bus = _bus(args, settings)
        try:
            app = create_app(settings, bus)
        except BaseException:
            bus.close()
            raise
    except (SettingsError, DatabaseError) as exc:
        print(f"rehab api: {exc}", file=sys.stderr)
        return 2
    # uvicorn shuts down gracefully on SIGTERM, then re-raises the signal under the handler
    # that was there before it: make that one a normal exit, so the bus is closed too.
    signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level)
    except (KeyboardInterrupt, SystemExit):
        pass
    finally:
        bus.close()
    return 0


def _exit_on_signal(signum, frame) -> None:
    raise SystemExit(0)


#: Variables that override this job's own flags (``Settings.from_env`` reads REHAB_API_<FIELD>
#: when the flag is missing), so a settings file's value (``--config``) yields to them.
ENV_VARS = {"host": "REHAB_API_HOST", "port": "REHAB_API_PORT", "db": "REHAB_API_DB",
            "allow_remote": "REHAB_API_ALLOW_REMOTE",
            "min_demonstrations": "REHAB_API_MIN_DEMONSTRATIONS",
            "lifetime_h": "REHAB_API_TOKEN_LIFETIME_H"}
