"""The files a clinic installs (``deploy/``) cannot rot: every settings file, its commented-out
examples included, loads through the services' own reader and names only real flags; every
systemd unit starts a real ``rehab`` job with real flags and a shipped settings file, with a
restart policy, a dedicated user and the same hardening; the README's deployment commands parse."""

from __future__ import annotations

import importlib
import re
import shlex
import tomllib
from pathlib import Path

import pytest

from rehab.cli import JOBS, build_parser, job_env_vars
from rehab.settings_file import load_settings, settings_from_table
from wire.network import validate_endpoint

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
SETTINGS = sorted(DEPLOY.glob("*/*.toml"))
UNITS = sorted(DEPLOY.glob("*/*.service"))
EXAMPLE_DEVICE = "hd2-1"
REHAB = "/opt/rehab/venv/bin/rehab"
HARDENING = {  # each unit has at least these (systemd-analyze security: 1.7 "OK")
    "NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
    "PrivateDevices": "yes", "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
    "ProtectControlGroups": "yes", "RestrictNamespaces": "yes", "RestrictSUIDSGID": "yes",
    "LockPersonality": "yes", "CapabilityBoundingSet": "", "SystemCallFilter": "@system-service",
}  # fmt: skip
PATH_KEYS = ("tls-ca", "tls-cert", "tls-key", "data", "db", "model-signing-key", "model-verify-key")


def job_of(settings_file: Path) -> str:
    """``gateway-hd2-1.toml`` -> ``gateway``; ``router.toml`` -> ``router``."""
    return settings_file.stem.split("-")[0]


def job_parser(job: str):
    parser = build_parser([job])
    return parser.parse_args([job])._job_parser


def commented_examples(path: Path) -> dict:
    """The ``# key = value`` lines of a settings file, as TOML (examples a reader may uncomment)."""
    lines = [m[1] for m in re.finditer(r"^# ?([a-z][a-z0-9-]* = .+)$", path.read_text(), re.M)]
    return tomllib.loads("\n".join(lines))


def unit_entries(path: Path) -> dict[str, dict[str, list[str]]]:
    """``{section: {key: [values...]}}`` of a systemd unit (keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for line in path.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        key, sep, value = line.partition("=")
        assert sep and current is not None, f"{path.name}: not a unit line: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def test_there_is_a_folder_per_host_role_with_each_service():
    shipped = {p.relative_to(DEPLOY).as_posix() for p in (*SETTINGS, *UNITS)}
    assert {
        "device-pc/gateway-hd2-1.toml", "device-pc/rehab-gateway@.service",
        "edge-box/router.toml", "edge-box/rehab-router.service",
        "edge-box/assist-hd2-1.toml", "edge-box/rehab-assist@.service",
        "server/learner.toml", "server/rehab-learner.service",
        "server/api.toml", "server/rehab-api.service",
    } <= shipped  # fmt: skip


@pytest.mark.parametrize("path", SETTINGS, ids=lambda p: p.relative_to(DEPLOY).as_posix())
def test_each_settings_file_loads_through_its_service_reader(path):
    job = job_of(path)
    parser = job_parser(job)
    module = importlib.import_module(next(j.module for j in JOBS if j.name == job))
    settings = load_settings(path, parser, env={}, env_vars=job_env_vars(module))
    assert settings.defaults or settings.fill
    examples = commented_examples(path)
    settings_from_table(parser, examples, source=f"commented examples of {path}")
    assert not set(examples) & set(tomllib.loads(path.read_text())), "an example repeats a key"


@pytest.mark.parametrize("path", SETTINGS, ids=lambda p: p.relative_to(DEPLOY).as_posix())
def test_each_settings_file_is_consistent_with_its_name_and_the_router(path):
    table = tomllib.loads(path.read_text())
    job = job_of(path)
    identity = job
    if job in ("gateway", "assist"):
        device = path.stem.split("-", 1)[1]
        assert table["device-id"] == device, "a device's file is named after its device id"
        identity = f"{job}-{device}"
    assert table["mode"] == ("router" if job == "router" else "client")
    # Its certificate is its identity (the router's ACL matches certificate names exactly).
    assert Path(table["tls-cert"]).name == f"{identity}.pem"
    assert Path(table["tls-key"]).name == f"{identity}.key"
    for key in PATH_KEYS:
        for value in ([table[key]] if isinstance(table.get(key), str) else table.get(key, [])):
            assert Path(value).is_absolute(), f"{key} = {value!r}: services run from any directory"
    router = tomllib.loads((DEPLOY / "edge-box" / "router.toml").read_text())
    port = router["listen"][0].rsplit(":", 1)[1]
    for endpoint in table.get("connect", []):
        validate_endpoint(endpoint)
        assert endpoint.startswith("tls/") and endpoint.endswith(f":{port}"), "clients dial the router"
    if job in ("gateway", "assist"):
        assert table["device-id"] in router["acl-devices"], "the router must grant every device"


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.relative_to(DEPLOY).as_posix())
def test_each_unit_starts_a_real_job_with_real_flags_and_a_shipped_settings_file(path):
    unit = unit_entries(path)
    service = unit["Service"]
    (exec_start,) = service["ExecStart"]
    argv = shlex.split(exec_start.replace("%i", EXAMPLE_DEVICE))
    assert argv[0] == REHAB
    job = argv[1]
    assert path.name == (f"rehab-{job}@.service" if "%i" in exec_start else f"rehab-{job}.service")
    build_parser(argv[1:]).parse_args(argv[1:])  # unknown job or flag: SystemExit
    config = Path(argv[argv.index("--config") + 1])
    assert config.parent == Path("/etc/rehab")
    shipped = path.parent / config.name
    assert shipped.is_file(), f"{path.name} reads {config}, which {path.parent.name}/ does not ship"
    assert job_of(shipped) == job
    # Settings a restart cannot fix (exit 2) are not restarted; crash loops end in "failed".
    assert service["Restart"] in (["always"], ["on-failure"]) and service["RestartSec"]
    assert service["RestartPreventExitStatus"] == ["2"]
    assert unit["Unit"]["StartLimitIntervalSec"] and unit["Unit"]["StartLimitBurst"]
    assert service["User"] == ["rehab"] and service["Group"] == ["rehab"]
    for key, value in HARDENING.items():
        assert service.get(key) == [value], f"{path.name}: {key}={value}"
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]


def test_the_units_harden_alike_and_keep_their_state_where_the_settings_say():
    hardening = {}
    for path in UNITS:
        service = unit_entries(path)["Service"]
        hardening[path.name] = {k: v for k, v in service.items() if k.startswith(
            ("Protect", "Private", "Restrict", "NoNew", "Capability", "Ambient", "SystemCall",
             "Lock", "UMask"))}  # fmt: skip
    first = next(iter(hardening.values()))
    assert all(h == first for h in hardening.values()), "a hardening change must reach every unit"
    for unit, settings, key in (("rehab-learner.service", "learner.toml", "data"),
                                ("rehab-api.service", "api.toml", "db")):  # fmt: skip
        (state,) = unit_entries(DEPLOY / "server" / unit)["Service"]["StateDirectory"]
        value = Path(tomllib.loads((DEPLOY / "server" / settings).read_text())[key])
        assert Path("/var/lib") / state in (value, value.parent), "ProtectSystem=strict: only it is writable"


def readme_deploy_commands() -> list[list[str]]:
    """The ``rehab ...`` commands in the README's "Deploying across a clinic" code blocks."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Deploying across a clinic", 1)[1].split("\n## ", 1)[0]
    commands = []
    for block in re.findall(r"```sh\n(.*?)```", section, re.S):
        for line in block.splitlines():
            words = shlex.split(line, comments=True)
            starts = [i for i, word in enumerate(words) if word == REHAB or (i == 0 and word == "rehab")]
            if starts:
                commands.append(words[starts[0] + 1:])
    return commands


def test_every_rehab_command_of_the_deployment_section_parses():
    commands = readme_deploy_commands()
    assert len(commands) >= 7
    for argv in commands:
        build_parser(argv).parse_args(argv)  # unknown job or flag: SystemExit
        if "--config" in argv:
            name = Path(argv[argv.index("--config") + 1]).name
            assert list(DEPLOY.glob(f"*/{name}")), f"README names {name}, not shipped"


def test_the_shipped_router_file_with_flags_for_the_certificates_prints_its_access_control(tmp_path):
    import json
    import os
    import subprocess
    import sys

    from wire.pki import throwaway_pki

    pki = throwaway_pki(tmp_path / "pki", ["router"])
    cert, key = pki.paths("router")
    router_file = DEPLOY / "edge-box" / "router.toml"
    argv = [sys.executable, "-m", "rehab.cli", "router", "--config", str(router_file),
            "--tls-ca", str(pki.ca), "--tls-cert", str(cert), "--tls-key", str(key), "--acl-print"]
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("REHAB_TLS", "REHAB_ZENOH", "REHAB_CONFIG"))}  # fmt: skip
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    subjects = {s["id"] for s in json.loads(out.stdout)["subjects"]}
    devices = tomllib.loads(router_file.read_text())["acl-devices"]
    assert {f"{role}-{d}" for d in devices for role in ("gateway", "assist")} <= subjects
