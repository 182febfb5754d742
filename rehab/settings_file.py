"""A service's settings file: TOML whose keys are that service's own flags, without ``--``.

    # /etc/rehab/gateway-hd2-1.toml       read by: rehab gateway --config FILE (or REHAB_CONFIG)
    device = "udp"
    device-id = "hd2-1"
    connect = ["tls/rehab-edge.clinic.local:7447"]
    tls-ca = "/etc/rehab/ca.pem"

Precedence, for every setting: command-line flag > environment variable > settings file >
default. The file's values become the parser's defaults, so a flag beats them exactly as it
beats any default. A setting that an environment variable also controls (the network's
``REHAB_ZENOH_*``/``REHAB_TLS_*``, ``REHAB_API_*``, the model keys: each job's ``ENV_VARS``) is
taken from the file only while none of its variables is set, because the services read the
environment only when the flag's value is missing, and a default from the file would hide it.
The three TLS files go together (the network takes them as a set: never half from each).

A repeatable flag (``--connect``) is not given the file's list as a default — argparse would
append the flag's values to it — but gets the list after parsing if the flag was absent.

Everything is checked before a service starts: a key that is no flag of that service, a table,
a value of the wrong type or outside the flag's choices is a :class:`SettingsFileError` that
names the file and the key. Paths are taken as on the command line (relative to the working
directory); the files in ``deploy/`` use absolute ones.
"""

from __future__ import annotations

import argparse
import difflib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Union

from wire.errors import InvalidSettingsError

__all__ = ["CONFIG_ENV", "SettingsFileError", "FileSettings", "add_config_argument", "read_table",
           "settings_from_table", "load_settings", "parse_with_settings", "file_keys"]

CONFIG_ENV = "REHAB_CONFIG"
#: flag ``dest`` -> the variable(s) that override it
EnvVars = Mapping[str, Union[str, tuple[str, ...]]]
_NOT_SETTINGS = frozenset({"help", "config"})


class SettingsFileError(InvalidSettingsError):
    """A settings file cannot be read or names a key or value its service does not take."""


@dataclass(frozen=True)
class FileSettings:
    """What a settings file contributes to one parser: ``defaults`` for ``set_defaults``,
    ``fill`` for repeatable flags left unset, and the keys the environment overrides."""

    source: str
    defaults: dict[str, Any] = field(default_factory=dict)
    fill: dict[str, Any] = field(default_factory=dict)
    overridden: dict[str, str] = field(default_factory=dict)  # key -> the variable that wins


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """``--config FILE``: the service's settings file (env REHAB_CONFIG)."""
    parser.add_argument("--config", default=None, metavar="FILE",
                        help=f"settings file (TOML; keys are this command's flags without "
                             f"'--'; env {CONFIG_ENV}). Flags and REHAB_* variables override it")


def file_keys(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Every key a settings file may hold for ``parser``: each long flag without ``--``."""
    keys = {}
    for action in parser._actions:  # noqa: SLF001 - argparse has no public list of its actions
        for option in action.option_strings:
            if option.startswith("--") and option[2:] not in _NOT_SETTINGS:
                keys[option[2:]] = action
    return keys


def read_table(path: str | Path) -> dict[str, Any]:
    """The TOML table in ``path``; unreadable or malformed files raise SettingsFileError."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise SettingsFileError(
            f"settings file {str(path)!r}: cannot read it ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsFileError(f"settings file {str(path)!r} is not valid TOML: {exc}") from None


def settings_from_table(parser: argparse.ArgumentParser, table: Mapping[str, Any], *, source: str,
                        env: Mapping[str, str] | None = None,
                        env_vars: EnvVars | None = None) -> FileSettings:
    """Check ``table`` against ``parser``'s flags and split it by how each value is applied.

    ``env_vars`` maps a flag's ``dest`` to the variables that override it (any one set: the
    file's value is dropped). Raises SettingsFileError naming ``source`` and the key.
    """
    env, env_vars = env or {}, env_vars or {}
    keys = file_keys(parser)
    defaults: dict[str, Any] = {}
    fill: dict[str, Any] = {}
    overridden: dict[str, str] = {}
    seen: dict[str, str] = {}
    for key, value in table.items():
        action = keys.get(key)
        if action is None:
            raise SettingsFileError(_unknown(source, key, value, keys, parser.prog))
        if action.dest in seen:
            raise SettingsFileError(
                f"{source}: {key!r} and {seen[action.dest]!r} are the same setting")
        seen[action.dest] = key
        converted = _value(action, key, value, source)
        shadowing = _variables(env_vars.get(action.dest, ()))
        winner = next((var for var in shadowing if var in env), None)
        if winner is not None:
            overridden[key] = winner
        elif isinstance(action, argparse._AppendAction):  # noqa: SLF001
            fill[action.dest] = converted
        else:
            defaults[action.dest] = converted
    return FileSettings(source, defaults, fill, overridden)


def load_settings(path: str | Path, parser: argparse.ArgumentParser, *,
                  env: Mapping[str, str] | None = None,
                  env_vars: EnvVars | None = None) -> FileSettings:
    """Read ``path`` and check it against ``parser`` (:func:`settings_from_table`)."""
    return settings_from_table(parser, read_table(path), source=f"settings file {str(path)!r}",
                               env=env, env_vars=env_vars)  # fmt: skip


def parse_with_settings(parser: argparse.ArgumentParser, argv: list[str], settings: FileSettings,
                        job_parser: argparse.ArgumentParser | None = None,
                        ) -> argparse.Namespace:  # fmt: skip
    """Parse ``argv`` with ``settings`` applied to ``job_parser`` (default: ``parser`` itself;
    for a subcommand, its own parser)."""
    job_parser = parser if job_parser is None else job_parser
    job_parser.set_defaults(**settings.defaults)
    args = parser.parse_args(argv)
    defaults = {a.dest: a.default for a in job_parser._actions}  # noqa: SLF001
    for dest, value in settings.fill.items():
        if getattr(args, dest, None) is defaults.get(dest):  # the flag was not given
            setattr(args, dest, value)
    return args


def _variables(names: str | tuple[str, ...]) -> tuple[str, ...]:
    return (names,) if isinstance(names, str) else tuple(names)


def _unknown(source: str, key: str, value: Any, keys: Mapping[str, Any], prog: str) -> str:
    if key in _NOT_SETTINGS:
        return f"{source}: {key!r} cannot be set in a settings file"
    if isinstance(value, dict):
        return (f"{source}: [{key}] is a table; the file is flat, one key per flag of "
                f"{prog!r} (e.g. connect = [...], tls-ca = \"...\")")  # fmt: skip
    close = difflib.get_close_matches(key.replace("_", "-"), keys, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"{source}: unknown key {key!r}: {prog!r} has no flag --{key}{hint}"


def _value(action: argparse.Action, key: str, value: Any, source: str) -> Any:
    """``value`` as the flag would have produced it, or SettingsFileError."""
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction,  # noqa: SLF001
                           argparse.BooleanOptionalAction)):
        if not isinstance(value, bool):
            raise SettingsFileError(f"{source}: {key!r} must be true or false, not {value!r}")
        return value
    if isinstance(action, argparse._AppendAction):  # noqa: SLF001
        items = value if isinstance(value, list) else [value]
        return [_scalar(action, key, item, source) for item in items]
    if type(action) is argparse._StoreAction and action.nargs in (None, "?"):  # noqa: SLF001
        return _scalar(action, key, value, source)
    raise SettingsFileError(f"{source}: {key!r} (--{key}) cannot be set in a settings file")


def _scalar(action: argparse.Action, key: str, value: Any, source: str) -> Any:
    kind = action.type
    if kind is int:
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif kind is float:
        ok, want = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
        value = float(value) if ok else value
    else:  # a string, or converted from one as argparse would (Path...)
        ok, want = isinstance(value, str), "a string"
    if not ok:
        raise SettingsFileError(f"{source}: {key!r} must be {want}, not {value!r} "
                                f"({type(value).__name__})")  # fmt: skip
    if kind not in (None, str, int, float):
        try:
            value = kind(value)
        except (TypeError, ValueError, argparse.ArgumentTypeError) as exc:
            raise SettingsFileError(f"{source}: {key!r} = {value!r}: {exc}") from None
    if action.choices is not None and value not in action.choices:
        choices = ", ".join(repr(c) for c in action.choices)
        raise SettingsFileError(f"{source}: {key!r} must be one of {choices}, not {value!r}")
    return value
