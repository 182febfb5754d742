"""Settings files (``--config``): flag > environment > file > default, through the real parsers
of the services, and every bad key or value refused with the file and the key named."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from clinic.config import Settings as ApiSettings
from rehab.cli import build_parser, job_env_vars
from rehab.settings_file import (SettingsFileError, parse_with_settings, read_table,
                                 settings_from_table)
from wire.network import DEFAULT_ENDPOINT, NetworkSettings

ROOT = Path(__file__).resolve().parents[2]
SOURCE = "settings file 'x.toml'"


def parse(argv: list[str], table: dict, env: dict | None = None) -> argparse.Namespace:
    """``rehab <argv>`` parsed with ``table`` as its settings file, as ``rehab.cli`` does."""
    env = env or {}
    parser = build_parser(argv)
    first = parser.parse_args(argv)
    module = importlib.import_module(first._job.module)
    settings = settings_from_table(first._job_parser, table, source=SOURCE, env=env,
                                   env_vars=job_env_vars(module))  # fmt: skip
    return parse_with_settings(parser, argv, settings, first._job_parser)


def network(argv: list[str], table: dict, env: dict | None = None) -> NetworkSettings:
    return NetworkSettings.from_args(parse(argv, table, env), env or {})


# -- precedence ---------------------------------------------------------------------------
FILE_EP, ENV_EP, FLAG_EP = "tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"


def test_network_endpoints_flag_beats_env_beats_file_beats_default():
    gateway = ["gateway"]
    assert network(gateway, {}).connect == (DEFAULT_ENDPOINT,)
    assert network(gateway, {"connect": [FILE_EP]}).connect == (FILE_EP,)
    env = {"REHAB_ZENOH_CONNECT": ENV_EP}
    assert network(gateway, {"connect": [FILE_EP]}, env).connect == (ENV_EP,)
    # A repeatable flag replaces the file's list; it is not appended to it.
    assert network([*gateway, "--connect", FLAG_EP], {"connect": [FILE_EP]}, env).connect == (FLAG_EP,)
    assert network([*gateway, "--connect", FLAG_EP], {"connect": [FILE_EP]}).connect == (FLAG_EP,)


@pytest.mark.parametrize("key,flag,var,dest,values", [
    ("lease-ms", "--lease-ms", "REHAB_ZENOH_LEASE_MS", "lease_ms", (2000, 3000, 4000)),
    ("rt-queue-size", "--rt-queue-size", "REHAB_ZENOH_RT_QUEUE", "realtime_queue_size", (8, 32, 64)),
    ("prefix", "--prefix", "REHAB_PREFIX", "prefix", ("file", "env", "flag")),
    ("mode", "--mode", "REHAB_ZENOH_MODE", "mode", ("peer", "client", "peer")),
])  # fmt: skip
def test_each_network_setting_follows_the_same_precedence(key, flag, var, dest, values):
    file_value, env_value, flag_value = values
    table, env = {key: file_value}, {var: str(env_value)}
    assert getattr(network(["learner"], table), dest) == file_value
    assert getattr(network(["learner"], table, env), dest) == env_value
    assert getattr(network(["learner", flag, str(flag_value)], table, env), dest) == flag_value


def test_booleans_from_the_file_yield_to_the_environment():
    assert network(["assist"], {"insecure": True}).insecure is True
    assert network(["assist"], {"insecure": True}, {"REHAB_INSECURE": "0"}).insecure is False
    assert network(["assist"], {"multicast-scouting": True}).multicast_scouting is True
    assert network(["assist"], {"multicast-scouting": True},
                   {"REHAB_ZENOH_MULTICAST": "false"}).multicast_scouting is False  # fmt: skip


def test_tls_files_are_one_set_any_variable_hides_all_three_file_values():
    table = {"tls-ca": "/etc/rehab/ca.pem", "tls-cert": "/etc/rehab/x.pem", "tls-key": "/etc/rehab/x.key"}
    args = parse(["api"], table)
    assert (args.tls_ca, args.tls_cert, args.tls_key) == tuple(table.values())
    args = parse(["api"], table, {"REHAB_TLS_CA": "/other/ca.pem"})
    assert (args.tls_ca, args.tls_cert, args.tls_key) == (None, None, None)  # never half and half


def test_a_service_own_settings_flag_beats_file_beats_default():
    assert parse(["gateway"], {}).rate_hz == 1000.0
    assert parse(["gateway"], {"rate-hz": 500}).rate_hz == 500.0  # an integer is a number
    assert parse(["gateway", "--rate-hz", "250"], {"rate-hz": 500}).rate_hz == 250.0
    # A flag given with the default's value still beats the file.
    assert parse(["gateway", "--device", "sim"], {"device": "udp"}).device == "sim"
    assert parse(["gateway"], {"device": "udp"}).device == "udp"
    assert parse(["learner"], {"data": "/var/lib/rehab/learner"}).data == Path("/var/lib/rehab/learner")


def test_model_keys_follow_flag_env_file():
    table = {"model-verify-key": ["/etc/rehab/model-signing.pub"]}
    assert parse(["assist"], table).model_verify_key == ["/etc/rehab/model-signing.pub"]
    # The variable set: the file's value is dropped, so the assist reads the variable.
    assert parse(["assist"], table, {"REHAB_MODEL_VERIFY_KEY": "/k.pub"}).model_verify_key is None
    assert parse(["assist", "--model-verify-key", "/f.pub"], table).model_verify_key == ["/f.pub"]
    table = {"model-signing-key": "/etc/rehab/model-signing.key"}
    assert parse(["learner"], table).model_signing_key == Path("/etc/rehab/model-signing.key")
    assert parse(["learner"], table, {"REHAB_MODEL_SIGNING_KEY": "/k"}).model_signing_key is None


def test_api_settings_flag_beats_env_beats_file_beats_default():
    def api(argv, table, env=None):
        args = parse(["api", *argv], table, env)
        return ApiSettings.from_env(env or {}, host=args.host, port=args.port, db=args.db,
                                    token_lifetime_h=args.lifetime_h)  # fmt: skip

    table = {"port": 8081, "db": "/var/lib/rehab/api/clinic.sqlite3", "lifetime-h": 8.0}
    assert api([], {}).port == 8080
    from_file = api([], table)
    assert (from_file.port, from_file.db, from_file.token_lifetime_h) == (8081, table["db"], 8.0)
    env = {"REHAB_API_PORT": "8082", "REHAB_API_TOKEN_LIFETIME_H": "4"}
    assert (api([], table, env).port, api([], table, env).token_lifetime_h) == (8082, 4.0)
    assert api(["--port", "8083"], table, env).port == 8083


def test_the_environment_overrides_are_reported_by_key():
    parser = build_parser(["router"])
    job_parser = parser.parse_args(["router"])._job_parser
    settings = settings_from_table(job_parser, {"listen": ["tcp/127.0.0.1:7447"], "lease-ms": 2000},
                                   source=SOURCE, env={"REHAB_ZENOH_LISTEN": "tcp/127.0.0.1:7448"},
                                   env_vars=job_env_vars(importlib.import_module("wire.router_main")))
    assert settings.overridden == {"listen": "REHAB_ZENOH_LISTEN"}
    assert settings.defaults == {"lease_ms": 2000} and settings.fill == {}


def test_the_override_tables_name_real_flags_and_variables_the_services_read():
    import inspect
    from dataclasses import fields

    import wire.network
    from rehab.cli import JOBS

    parser = argparse.ArgumentParser()
    wire.network.add_network_arguments(parser)
    assert set(wire.network.NETWORK_ENV_VARS) == {a.dest for a in parser._actions} - {"help"}
    api_fields = {f.name for f in fields(ApiSettings)}
    for job in (j for j in JOBS if j.settings_file):
        module = importlib.import_module(job.module)
        dests = {a.dest for a in parse([job.name], {})._job_parser._actions}
        for dest, names in job_env_vars(module).items():
            assert dest in dests, f"{job.name}: no flag for {dest}"
            for name in (names,) if isinstance(names, str) else names:
                if name.startswith("REHAB_API_"):  # clinic.config reads REHAB_API_<FIELD>
                    assert name.removeprefix("REHAB_API_").lower() in api_fields, name
                else:
                    assert name in inspect.getsource(module) + inspect.getsource(wire.network), name


# -- errors -------------------------------------------------------------------------------
@pytest.mark.parametrize("job,table,message", [
    ("gateway", {"device_id": "hd2-1"}, r"unknown key 'device_id'.*did you mean 'device-id'"),
    ("router", {"device-id": "hd2-1"}, r"unknown key 'device-id': 'rehab router' has no flag"),
    ("gateway", {"zenoh": {"connect": ["x"]}}, r"\[zenoh\] is a table; the file is flat"),
    ("gateway", {"config": "/other.toml"}, r"'config' cannot be set in a settings file"),
    ("gateway", {"help": True}, r"'help' cannot be set"),
    ("api", {"action": "serve"}, r"unknown key 'action'"),  # positionals are not settings
    ("gateway", {"rate-hz": "fast"}, r"'rate-hz' must be a number, not 'fast' \(str\)"),
    ("gateway", {"rate-hz": True}, r"'rate-hz' must be a number, not True \(bool\)"),
    ("gateway", {"lease-ms": 1.5}, r"'lease-ms' must be an integer, not 1.5 \(float\)"),
    ("api", {"port": "8080"}, r"'port' must be an integer, not '8080' \(str\)"),
    ("gateway", {"insecure": "yes"}, r"'insecure' must be true or false, not 'yes'"),
    ("gateway", {"connect": ["tcp/10.0.0.1:7447", 7447]}, r"'connect' must be a string, not 7447"),
    ("gateway", {"device": "usb"}, r"'device' must be one of 'sim', 'udp', not 'usb'"),
    ("gateway", {"mode": "server"}, r"'mode' must be one of 'client', 'peer', 'router'"),
    ("learner", {"data": 3}, r"'data' must be a string, not 3 \(int\)"),
])  # fmt: skip
def test_bad_keys_and_values_name_the_file_and_the_key(job, table, message):
    parser = build_parser([job])
    job_parser = parser.parse_args([job])._job_parser
    with pytest.raises(SettingsFileError, match=r"^settings file 'x.toml': .*" + message):
        settings_from_table(job_parser, table, source=SOURCE)


def test_unreadable_and_malformed_files_are_errors_naming_the_file(tmp_path):
    with pytest.raises(SettingsFileError, match=r"settings file '.*missing.toml': cannot read it"):
        read_table(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text('connect = ["tls/x:1"\n')
    with pytest.raises(SettingsFileError, match=r"settings file '.*bad.toml' is not valid TOML"):
        read_table(bad)


# -- the real command line ----------------------------------------------------------------
def _rehab(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os

    ours = ("REHAB_TLS", "REHAB_INSECURE", "REHAB_ZENOH", "REHAB_CONFIG")
    base = {k: v for k, v in os.environ.items() if not k.startswith(ours)}
    return subprocess.run([sys.executable, "-m", "rehab.cli", *args], capture_output=True,
                          text=True, timeout=120, cwd=ROOT, env={**base, **(env or {})})


def test_rehab_reads_config_and_rehab_config_and_refuses_a_bad_file(tmp_path):
    # A tls/ endpoint without certificates is refused before any session opens (no router
    # needed): the message proves the endpoint came from the file.
    conf = tmp_path / "assist.toml"
    conf.write_text('device-id = "hd2-9"\nconnect = ["tls/127.0.0.1:1"]\n')
    by_flag, by_env = _rehab("assist", "--config", str(conf)), _rehab("assist", env={"REHAB_CONFIG": str(conf)})
    for out in (by_flag, by_env):
        assert out.returncode == 2, (out.stdout[-2000:], out.stderr[-2000:])
        assert f"settings from {conf}" in out.stderr
        assert "endpoint 'tls/127.0.0.1:1' is tls/ but no TLS certificates" in out.stderr
    conf.write_text('device-id = "hd2-9"\nrate-hz = 1000\n')
    out = _rehab("assist", "--config", str(conf))
    assert out.returncode == 2
    assert f"rehab assist: settings file '{conf}': unknown key 'rate-hz'" in out.stderr
