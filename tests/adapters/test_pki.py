"""The clinic PKI (wire.pki, ``rehab pki``) and the TLS part of the one network configuration
(wire.network: TlsSettings, the zenoh entries it inserts, validation, require_secure)."""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import logging
import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from rehab.cli import main as rehab_main
from wire import pki
from wire.errors import InvalidSettingsError
from wire.network import (DEFAULT_ENDPOINT, DEFAULT_TLS_ENDPOINT, NetworkSettings, TlsSettings,
                          add_network_arguments)  # fmt: skip


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def ca_dir(tmp_path):
    d = tmp_path / "pki"
    pki.make_ca(d, "St Example", days=365)
    return d


# -- the CA ---------------------------------------------------------------------------------
def test_ca_is_a_p256_ca_with_a_private_key_file(ca_dir):
    cert = _cert(ca_dir / pki.CA_CERT)
    key_path = ca_dir / pki.CA_KEY
    assert _mode(key_path) == 0o600
    assert key_path.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")  # PKCS#8
    key = serialization.load_pem_private_key(key_path.read_bytes(), None)
    assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
    bc = cert.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and bc.value.ca and bc.value.path_length == 0
    assert cert.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign
    cert.verify_directly_issued_by(cert)  # self-signed
    assert cert.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)[0].value == "St Example"
    left = cert.not_valid_after_utc - dt.datetime.now(dt.timezone.utc)
    assert dt.timedelta(days=364) < left <= dt.timedelta(days=365)


def test_an_existing_ca_is_never_replaced(ca_dir):
    before = (ca_dir / pki.CA_CERT).read_bytes()
    with pytest.raises(pki.PkiError, match="already holds a CA"):
        pki.make_ca(ca_dir)
    assert (ca_dir / pki.CA_CERT).read_bytes() == before
    assert rehab_main(["pki", "init", "--dir", str(ca_dir)]) == 2


def test_issue_needs_a_ca(tmp_path):
    with pytest.raises(pki.PkiError, match="no CA"):
        pki.issue(tmp_path, "router")


# -- service certificates -------------------------------------------------------------------
def test_issued_certificate_names_the_service_and_its_addresses(ca_dir):
    cert_path, key_path = pki.issue(ca_dir, "router", ["127.0.0.1", "::1"], ["localhost", "bus.clinic"], days=90)
    assert (cert_path, key_path) == (ca_dir / "router.pem", ca_dir / "router.key")
    assert _mode(key_path) == 0o600
    cert = _cert(cert_path)
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "router"
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1"),
                                                       ipaddress.ip_address("::1")]
    assert san.get_values_for_type(x509.DNSName) == ["localhost", "bus.clinic"]
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    ca = _cert(ca_dir / pki.CA_CERT)
    cert.verify_directly_issued_by(ca)  # the chain verifies
    assert cert.issuer == ca.subject
    info = pki.verify_cert(ca_dir, "router")
    assert info.cn == "router" and info.ips == ("127.0.0.1", "::1") and info.signed_by_ca
    assert 89 < info.days_left() <= 90


def test_a_client_certificate_needs_no_san(ca_dir):
    cert_path, _ = pki.issue(ca_dir, "gateway-hd2-1")
    with pytest.raises(x509.ExtensionNotFound):
        _cert(cert_path).extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert pki.verify_cert(ca_dir, "gateway-hd2-1").cn == "gateway-hd2-1"


def test_a_certificate_of_another_ca_does_not_verify(ca_dir, tmp_path):
    other = pki.throwaway_pki(tmp_path / "other", ["api"])
    (ca_dir / "api.pem").write_bytes(other.paths("api")[0].read_bytes())
    (ca_dir / "api.key").write_bytes(other.paths("api")[1].read_bytes())
    with pytest.raises(pki.PkiError, match="not signed by"):
        pki.verify_cert(ca_dir, "api")
    with pytest.raises(Exception):
        _cert(ca_dir / "api.pem").verify_directly_issued_by(_cert(ca_dir / pki.CA_CERT))
    listed = {info.cn: info for info in pki.list_certs(ca_dir)}
    assert listed["api"].signed_by_ca is False


def test_a_key_that_is_not_the_certificates_is_caught(ca_dir):
    pki.issue(ca_dir, "api")
    pki.issue(ca_dir, "learner")
    (ca_dir / "api.key").write_bytes((ca_dir / "learner.key").read_bytes())
    with pytest.raises(pki.PkiError, match="is not the key of"):
        pki.verify_cert(ca_dir, "api")


@pytest.mark.parametrize("bad", ["", "a/b", "gateway-*", "ca", "x y", "-lead", "a" * 65])
def test_names_that_cannot_be_identities_are_refused(ca_dir, bad):
    with pytest.raises(pki.PkiError):
        pki.issue(ca_dir, bad)


def test_bad_addresses_are_refused(ca_dir):
    with pytest.raises(pki.PkiError):
        pki.issue(ca_dir, "router", ips=["300.1.1.1"])
    with pytest.raises(pki.PkiError):
        pki.issue(ca_dir, "router", dns=["bad name"])


def test_renew_keeps_name_and_sans_with_a_new_key_and_validity(ca_dir):
    pki.issue(ca_dir, "router", ["127.0.0.1"], ["localhost"], days=5)
    old = _cert(ca_dir / "router.pem")
    old_key = (ca_dir / "router.key").read_bytes()
    pki.renew(ca_dir, "router", days=200)
    new = _cert(ca_dir / "router.pem")
    assert new.serial_number != old.serial_number
    assert new.not_valid_after_utc - old.not_valid_after_utc > dt.timedelta(days=190)
    assert (new.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            == old.extensions.get_extension_for_class(x509.SubjectAlternativeName).value)  # fmt: skip
    assert (ca_dir / "router.key").read_bytes() != old_key
    assert pki.verify_cert(ca_dir, "router").days_left() > 199
    with pytest.raises(pki.PkiError, match="no certificate"):
        pki.renew(ca_dir, "never-issued")


def test_validity_never_outlives_the_ca(ca_dir):
    pki.issue(ca_dir, "api", days=5000)
    assert _cert(ca_dir / "api.pem").not_valid_after_utc <= _cert(ca_dir / pki.CA_CERT).not_valid_after_utc


def test_list_flags_certificates_expiring_within_30_days(ca_dir, capsys):
    pki.issue(ca_dir, "router", ["127.0.0.1"], days=400)
    pki.issue(ca_dir, "learner", days=10)
    pki.issue(ca_dir, "api", start=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=3), days=1)
    infos = {info.cn: info for info in pki.list_certs(ca_dir)}
    assert infos["St Example rehab CA"].is_ca
    assert not infos["router"].expiring() and infos["learner"].expiring() and not infos["learner"].expired()
    assert infos["api"].expired()
    assert rehab_main(["pki", "list", "--dir", str(ca_dir)]) == 1  # something needs attention
    out = capsys.readouterr().out
    lines = {line.split()[0]: line for line in out.splitlines() if not line.startswith("CA ")}
    assert lines["router"].rstrip().endswith("ok") and "127.0.0.1" in lines["router"]
    assert "EXPIRES IN < 30 DAYS" in lines["learner"]
    assert "EXPIRED" in lines["api"]
    (ca_dir / "learner.pem").unlink()
    (ca_dir / "api.pem").unlink()
    assert rehab_main(["pki", "list", "--dir", str(ca_dir)]) == 0


def test_cli_init_issue_renew(tmp_path, capsys):
    d = str(tmp_path / "clinic")
    assert rehab_main(["pki", "init", "--dir", d, "--clinic", "Clinic A", "--days", "100"]) == 0
    assert rehab_main(["pki", "issue", "--dir", d, "--name", "router", "--ip", "127.0.0.1",
                       "--dns", "localhost", "--days", "50"]) == 0  # fmt: skip
    assert rehab_main(["pki", "issue", "--dir", d, "--name", "gateway-hd2-1"]) == 0
    assert rehab_main(["pki", "renew", "--dir", d, "--name", "router", "--days", "60"]) == 0
    info = pki.verify_cert(d, "router")
    assert info.ips == ("127.0.0.1",) and info.dns == ("localhost",) and 59 < info.days_left() <= 60
    assert rehab_main(["pki", "issue", "--dir", d, "--name", "bad/name"]) == 2
    assert rehab_main(["pki"]) == 2


def test_throwaway_pki_and_devices(tmp_path):
    p = pki.throwaway_pki(tmp_path, ["router", "gateway-hd2-1", "assist-hd2-1", "assist-hd2-2", "learner"])
    for cn in p.identities:
        assert pki.verify_cert(tmp_path, cn).ips == ("127.0.0.1",)
    assert pki.devices_in(tmp_path) == ["hd2-1", "hd2-2"]
    cert, key = p.paths("learner")
    # (and the learner's model-signing key: tests/adapters/test_model_signing_keys.py)
    assert p.args("learner")[:6] == ["--tls-ca", str(p.ca), "--tls-cert", str(cert), "--tls-key", str(key)]
    assert p.env("learner").items() >= {"REHAB_TLS_CA": str(p.ca), "REHAB_TLS_CERT": str(cert),
                                        "REHAB_TLS_KEY": str(key)}.items()  # fmt: skip
    assert p.tls("learner") == TlsSettings(str(p.ca), str(cert), str(key))


# -- TLS in the network settings ------------------------------------------------------------
@pytest.fixture(scope="module")
def tpki(tmp_path_factory):
    return pki.throwaway_pki(tmp_path_factory.mktemp("tls"), ["router", "api"])


def _parse(argv, env=None, default_mode="client"):
    parser = argparse.ArgumentParser()
    add_network_arguments(parser)
    return NetworkSettings.from_args(parser.parse_args(argv), env or {}, default_mode=default_mode)


def test_nothing_set_stays_plain_tcp_as_today():
    s = NetworkSettings.from_env({})
    assert s.connect == (DEFAULT_ENDPOINT,) and s.tls is None and not s.secure and not s.insecure
    entries = s.zenoh_entries()
    assert "transport/link/tls" not in entries and "transport/link/protocols" not in entries
    assert set(entries) == {"mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled",
                            "connect/timeout_ms", "connect/retry", "transport/link/tx/queue/size/real_time",
                            "transport/link/tx/lease"}  # fmt: skip
    assert _parse([]) == s


def test_client_tls_entries(tpki):
    s = NetworkSettings(connect=("tls/127.0.0.1:7447",), tls=tpki.tls("api"))
    entries = s.zenoh_entries()
    assert entries["transport/link/protocols"] == ["tls"]
    cert, key = tpki.paths("api")
    assert entries["transport/link/tls"] == {
        "root_ca_certificate": str(tpki.ca), "enable_mtls": True, "verify_name_on_connect": True,
        "close_link_on_expiration": True, "connect_certificate": str(cert), "connect_private_key": str(key),
    }  # fmt: skip
    assert s.secure and s.require_secure() is s
    cfg = s.to_zenoh_config()  # zenoh accepts every key
    assert '"enable_mtls":true' in cfg.get_json("transport/link/tls")
    assert cfg.get_json("transport/link/protocols") == '["tls"]'


def test_router_tls_entries_present_and_require_the_certificate(tpki):
    s = NetworkSettings(mode="router", connect=(), listen=("tls/127.0.0.1:7447",), tls=tpki.tls("router"))
    tls = s.zenoh_entries()["transport/link/tls"]
    cert, key = tpki.paths("router")
    assert tls["listen_certificate"] == str(cert) and tls["listen_private_key"] == str(key)
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(tpki.ca)
    extra = {"access_control": {"enabled": True, "default_permission": "deny"}}
    cfg = s.to_zenoh_config(extra)
    assert '"default_permission":"deny"' in cfg.get_json("access_control")


def test_tcp_endpoint_with_tls_is_an_error(tpki):
    with pytest.raises(InvalidSettingsError, match="not tls/"):
        NetworkSettings(connect=("tcp/127.0.0.1:7447",), tls=tpki.tls("api"))
    with pytest.raises(InvalidSettingsError, match="not tls/"):
        NetworkSettings(mode="router", connect=(), listen=("tcp/127.0.0.1:7447",), tls=tpki.tls("router"))
    env = {**tpki.env("api"), "REHAB_ZENOH_CONNECT": "tcp/10.0.0.1:7447"}
    with pytest.raises(InvalidSettingsError, match="not tls/"):
        NetworkSettings.from_env(env)


def test_tls_endpoint_without_tls_is_an_error():
    with pytest.raises(InvalidSettingsError, match="no TLS certificates"):
        NetworkSettings(connect=("tls/127.0.0.1:7447",))
    with pytest.raises(InvalidSettingsError, match="no TLS certificates"):
        _parse(["--connect", "tls/127.0.0.1:7447"])


def test_env_and_flags_configure_tls_and_default_endpoints_follow(tpki):
    s = NetworkSettings.from_env(tpki.env("api"))
    assert s.tls == tpki.tls("api") and s.connect == (DEFAULT_TLS_ENDPOINT,)
    r = NetworkSettings.from_env(tpki.env("router"), mode="router")
    assert r.listen == (DEFAULT_TLS_ENDPOINT,) and r.connect == ()
    f = _parse(tpki.args("api") + ["--connect", "tls/192.168.1.5:7447"])
    assert f.tls == tpki.tls("api") and f.connect == ("tls/192.168.1.5:7447",)
    # flags win over the environment as a whole set
    assert _parse(tpki.args("api"), env=tpki.env("router")).tls == tpki.tls("api")


def test_partial_or_missing_tls_files_are_errors(tpki, tmp_path):
    env = tpki.env("api")
    del env["REHAB_TLS_KEY"]
    with pytest.raises(InvalidSettingsError, match="missing key"):
        NetworkSettings.from_env(env)
    with pytest.raises(InvalidSettingsError, match="missing CA"):
        _parse(["--tls-cert", str(tpki.paths("api")[0]), "--tls-key", str(tpki.paths("api")[1])])
    with pytest.raises(InvalidSettingsError, match="does not exist"):
        TlsSettings(str(tpki.ca), str(tmp_path / "nope.pem"), str(tpki.paths("api")[1]))


def test_require_secure_refuses_plain_unless_insecure_is_explicit(caplog):
    with pytest.raises(InvalidSettingsError, match="no TLS certificates configured"):
        NetworkSettings().require_secure()
    with caplog.at_level(logging.WARNING, logger="rehab.wire.network"):
        s = NetworkSettings.from_env({"REHAB_INSECURE": "1"})
        assert s.insecure and not s.secure and s.require_secure() is s
    assert any("INSECURE" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="rehab.wire.network"):
        _parse(["--insecure"]).to_zenoh_config()
    assert any("INSECURE" in r.getMessage() for r in caplog.records)
    assert not NetworkSettings.from_env({"REHAB_INSECURE": "0"}).insecure


def test_tls_and_insecure_together_is_an_error(tpki):
    with pytest.raises(InvalidSettingsError, match="choose one"):
        NetworkSettings.from_env({**tpki.env("api"), "REHAB_INSECURE": "1"})
