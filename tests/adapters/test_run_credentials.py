"""The secure bus is the default: each service's identity follows from its command line, a run's
throwaway CA issues exactly those certificates, and a service without certificates refuses to
start unless told ``--insecure``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rehab.processes import ProcessGroup
from rehab.run_credentials import RunCredentials, identity_of

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("job,identity", [
    (["router", "--listen", "tls/127.0.0.1:7447"], "router"),
    (["gateway", "--device", "sim", "--device-id", "hd2-7"], "gateway-hd2-7"),
    (["gateway", "--device", "sim"], "gateway-hd2-1"),  # the gateway's default device id
    (["assist", "--device-id=hd2-2"], "assist-hd2-2"),
    (["learner", "--data", "x"], "learner"),
    (["api", "--port", "8080"], "api"),
    (["api", "create-admin-token", "--db", "x"], None),  # never on the bus
    (["sim", "door"], None),
    ([], None),
])  # fmt: skip
def test_identity_of_a_service_command_line(job, identity):
    assert identity_of(job) == identity


def test_a_run_issues_one_certificate_per_identity_and_the_group_hands_it_out(tmp_path):
    creds = RunCredentials(tmp_path / "pki", ["hd2-1", "hd2-2", "hd2-1"], extra=("stranger",))
    assert creds.devices == ("hd2-1", "hd2-2")
    for cn in ("router", "learner", "api", "gateway-hd2-1", "assist-hd2-2", "stranger"):
        assert creds.has(cn) and Path(creds.env(cn)["REHAB_TLS_CERT"]).is_file()
    with pytest.raises(KeyError, match="no certificate for 'gateway-hd2-9'"):
        creds.env("gateway-hd2-9")
    assert creds.router_args() == ["--acl-devices", "hd2-1,hd2-2"]
    assert creds.settings("api", creds.endpoint(7447)).secure
    # The group gives a started service the certificate of its identity, and nothing otherwise.
    group = ProcessGroup(tmp_path / "logs", credentials=creds)
    assert creds.env_for(["assist", "--device-id", "hd2-2"])["REHAB_TLS_KEY"].endswith("assist-hd2-2.key")
    assert creds.env_for(["sim", "door"]) == {}
    proc = group.start("probe", "sim", "--help", env={"X": "1"})
    proc.popen.wait(60)
    group.stop_all()


def test_a_run_across_hosts_names_their_addresses_in_every_certificate(tmp_path):
    """Clients verify the router's certificate against the address they dial: a run whose hosts
    reach the router on another address lists it (``ips``); the default stays loopback."""
    from wire.pki import read_cert

    creds = RunCredentials(tmp_path / "hosts", ["hd2-1"], ips=("127.0.0.1", "10.231.0.3", "127.0.0.1"))
    for cn in ("router", "gateway-hd2-1", "api"):
        assert read_cert(creds.env(cn)["REHAB_TLS_CERT"]).ips == ("127.0.0.1", "10.231.0.3")
    default = RunCredentials(tmp_path / "loopback", ["hd2-1"])
    assert read_cert(default.env("router")["REHAB_TLS_CERT"]).ips == ("127.0.0.1",)


def _bare_env() -> dict:
    return {k: v for k, v in os.environ.items() if not k.startswith(("REHAB_TLS", "REHAB_INSECURE"))}


@pytest.mark.parametrize("job", [
    ["router", "--listen", "tcp/127.0.0.1:1"],
    ["gateway", "--device", "sim", "--connect", "tcp/127.0.0.1:1"],
    ["assist", "--connect", "tcp/127.0.0.1:1"],
    ["learner", "--connect", "tcp/127.0.0.1:1"],
    ["api", "--port", "1", "--db", "{tmp}/c.sqlite3", "--connect", "tcp/127.0.0.1:1"],
])  # fmt: skip
def test_every_service_refuses_an_unauthenticated_bus_unless_told_insecure(job, tmp_path):
    argv = [sys.executable, "-m", "rehab.cli", *[a.format(tmp=tmp_path) for a in job]]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=ROOT, env=_bare_env())
    assert out.returncode == 2, (out.returncode, out.stdout[-2000:], out.stderr[-2000:])
    assert "no TLS certificates configured" in out.stderr and "--insecure" in out.stderr
