"""A clinic's own certificate authority for the Zenoh bus (TLS with mutual authentication).

Every service presents a certificate signed by the clinic CA; the router accepts only those,
and its access control (:mod:`wire.acl`) reads the certificate's common name (CN) as the
service's identity: ``router``, ``gateway-<device>``, ``assist-<device>``, ``learner``, ``api``.

Directory layout (``DIR``)::

    DIR/ca.pem            the CA certificate (give it to every service: REHAB_TLS_CA)
    DIR/ca.key            the CA private key (mode 0600; keep it off the services' hosts)
    DIR/<cn>.pem          a service certificate (REHAB_TLS_CERT)
    DIR/<cn>.key          its private key (mode 0600; REHAB_TLS_KEY)
    DIR/model-signing.key the learner's Ed25519 model-signing key (mode 0600; wire.model_signing)
    DIR/model-signing.pub its public key, for every assist

Keys are EC P-256 in unencrypted PKCS#8 PEM (zenoh reads them without a passphrase, so the
file mode is the protection). Command line::

    rehab pki init  --dir DIR [--clinic NAME] [--days 3650]
    rehab pki issue --dir DIR --name CN [--ip 127.0.0.1 ...] [--dns localhost ...] [--days 825]
    rehab pki renew --dir DIR --name CN [--days N]      # same CN and SANs, new key, new validity
    rehab pki list  --dir DIR                           # CN, expiry; flags < 30 days left
    rehab pki model-key --dir DIR [--rotate]            # the model-signing pair (init makes one)

Python: :func:`make_ca`, :func:`issue`, :func:`renew`, :func:`list_certs`, :func:`verify_cert`,
:func:`throwaway_pki` (a CA plus one certificate per identity, for tests and the demo),
:func:`devices_in` (device ids named by the gateway/assist certificates, for the router's ACL).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import ipaddress
import os
import re
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

__all__ = [
    "CA_CERT", "CA_KEY", "CertInfo", "Pki", "PkiError", "make_ca", "issue", "renew", "list_certs",
    "verify_cert", "throwaway_pki", "devices_in", "cert_paths", "EXPIRY_WARNING_DAYS",
]

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
EXPIRY_WARNING_DAYS = 30
DEFAULT_CA_DAYS = 3650
DEFAULT_CERT_DAYS = 825  # the longest validity browsers accept for TLS server certificates
_CLOCK_SKEW = _dt.timedelta(minutes=5)
_CN_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
SERVICE_ROLES = ("router", "gateway", "assist", "learner", "api")


class PkiError(ValueError):
    """A PKI operation cannot be done (missing CA, bad name, existing file...)."""


def _crypto():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def validate_cn(cn: str) -> str:
    """A certificate name usable as a file name and an ACL subject (no globs, no '/')."""
    if not isinstance(cn, str) or not _CN_RE.match(cn) or cn in ("ca",):
        raise PkiError(
            f"name {cn!r} must be 1-64 characters of letters, digits, '.', '_', '-' "
            "(starting with a letter or digit), and not 'ca'"
        )
    return cn


def cert_paths(directory: str | Path, cn: str) -> tuple[Path, Path]:
    """``(DIR/<cn>.pem, DIR/<cn>.key)``."""
    d = Path(directory)
    return d / f"{validate_cn(cn)}.pem", d / f"{cn}.key"


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` atomically to ``path`` with ``mode`` (mkstemp creates it 0600, so a key is
    never briefly world-readable)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_private(path: Path, data: bytes) -> None:
    _write(path, data, 0o600)


def _write_public(path: Path, data: bytes) -> None:
    _write(path, data, 0o644)


def _new_key():
    _, _, _, ec, _, _ = _crypto()
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())  # fmt: skip


def _load_ca(directory: Path):
    x509, _, serialization, _, _, _ = _crypto()
    cert_path, key_path = directory / CA_CERT, directory / CA_KEY
    if not cert_path.is_file() or not key_path.is_file():
        raise PkiError(f"no CA in {directory} (expected {CA_CERT} and {CA_KEY}: run 'rehab pki init')")
    ca_cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    ca_key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    return ca_cert, ca_key


def make_ca(directory: str | Path, clinic: str = "Rehab clinic", days: int = DEFAULT_CA_DAYS,
            *, overwrite: bool = False) -> tuple[Path, Path]:  # fmt: skip
    """Create the clinic CA in ``directory``: ``(ca.pem, ca.key)``; refuses to replace one."""
    x509, hashes, _, _, _, NameOID = _crypto()
    d = Path(directory)
    cert_path, key_path = d / CA_CERT, d / CA_KEY
    if not overwrite and (cert_path.exists() or key_path.exists()):
        raise PkiError(f"{d} already holds a CA ({CA_CERT}/{CA_KEY}); every issued certificate "
                       "depends on it, so it is never replaced silently")  # fmt: skip
    if days < 1:
        raise PkiError(f"days {days} must be >= 1")
    key = _new_key()
    name = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, clinic),
        x509.NameAttribute(NameOID.COMMON_NAME, f"{clinic} rehab CA"),
    ])  # fmt: skip
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW).not_valid_after(now + _dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )  # fmt: skip
    _write_private(key_path, _key_pem(key))
    _write_public(cert_path, cert.public_bytes(_crypto()[2].Encoding.PEM))
    return cert_path, key_path


def issue(directory: str | Path, cn: str, ips: Iterable[str] = (), dns: Iterable[str] = (),
          days: int = DEFAULT_CERT_DAYS, *, start: _dt.datetime | None = None) -> tuple[Path, Path]:  # fmt: skip
    """Issue a service certificate of common name ``cn`` signed by the CA in ``directory``.

    ``ips``/``dns`` become subjectAltNames: a client that connects to ``tls/127.0.0.1:7447``
    verifies that the router's certificate names ``127.0.0.1``. Returns ``(cert, key)`` paths;
    an existing certificate of that name is replaced (with a new key). ``start`` (default now)
    is when the validity begins; tests back-date it to make an expired certificate.
    """
    x509, hashes, serialization, _, EKU, NameOID = _crypto()
    d = Path(directory)
    validate_cn(cn)
    if days < 1:
        raise PkiError(f"days {days} must be >= 1")
    try:
        ip_values = [ipaddress.ip_address(ip) for ip in ips]
    except ValueError as exc:
        raise PkiError(str(exc)) from None
    dns_values = [str(n) for n in dns]
    for name in dns_values:
        if not name or any(c.isspace() for c in name):
            raise PkiError(f"DNS name {name!r} is not valid")
    ca_cert, ca_key = _load_ca(d)
    orgs = ca_cert.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)
    org = str(orgs[0].value) if orgs else "rehab"
    key = _new_key()
    now = start or _now()
    not_after = min(now + _dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, org),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]))
        .issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW).not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=True, key_cert_sign=False, crl_sign=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        # Every node is both: the router serves TLS, every service authenticates as a client (mTLS).
        .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                       critical=False)
    )  # fmt: skip
    sans = [x509.IPAddress(ip) for ip in ip_values] + [x509.DNSName(n) for n in dns_values]
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    cert_path, key_path = cert_paths(d, cn)
    _write_private(key_path, _key_pem(key))
    _write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    return cert_path, key_path


@dataclass(frozen=True)
class CertInfo:
    """What ``rehab pki list`` shows of one certificate."""

    cn: str
    path: Path
    not_before: _dt.datetime
    not_after: _dt.datetime
    ips: tuple[str, ...] = ()
    dns: tuple[str, ...] = ()
    is_ca: bool = False
    signed_by_ca: bool = True
    serial: int = 0

    def days_left(self, now: _dt.datetime | None = None) -> float:
        return (self.not_after - (now or _now())).total_seconds() / 86400.0

    def expired(self, now: _dt.datetime | None = None) -> bool:
        return self.days_left(now) <= 0

    def expiring(self, within_days: float = EXPIRY_WARNING_DAYS, now: _dt.datetime | None = None) -> bool:
        return self.days_left(now) <= within_days


def read_cert(path: str | Path, ca_cert=None) -> CertInfo:
    """The :class:`CertInfo` of one PEM certificate (``signed_by_ca`` checked if ``ca_cert``)."""
    x509, _, _, _, _, NameOID = _crypto()
    cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        ips = tuple(str(ip) for ip in san.get_values_for_type(x509.IPAddress))
        dns = tuple(san.get_values_for_type(x509.DNSName))
    except x509.ExtensionNotFound:
        ips, dns = (), ()
    try:
        is_ca = bool(cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca)
    except x509.ExtensionNotFound:
        is_ca = False
    signed = True
    if ca_cert is not None:
        signed = _issued_by(cert, ca_cert)
    return CertInfo(str(cns[0].value) if cns else "", Path(path), cert.not_valid_before_utc,
                    cert.not_valid_after_utc, ips, dns, is_ca, signed, cert.serial_number)  # fmt: skip


def _issued_by(cert, ca_cert) -> bool:
    try:
        cert.verify_directly_issued_by(ca_cert)
        return True
    except Exception:  # noqa: BLE001 - ValueError/TypeError/InvalidSignature: not ours
        return False


def verify_cert(directory: str | Path, cn: str) -> CertInfo:
    """Check ``DIR/<cn>.pem`` chains to ``DIR/ca.pem``, is valid now and its key matches.

    Returns its :class:`CertInfo`; raises :class:`PkiError` saying what is wrong.
    """
    x509, _, serialization, _, _, _ = _crypto()
    d = Path(directory)
    ca_cert = x509.load_pem_x509_certificate((d / CA_CERT).read_bytes())
    cert_path, key_path = cert_paths(d, cn)
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    if not _issued_by(cert, ca_cert):
        raise PkiError(f"{cert_path} is not signed by {d / CA_CERT}")
    now = _now()
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise PkiError(f"{cert_path} is not valid now (valid {cert.not_valid_before_utc} to "
                       f"{cert.not_valid_after_utc})")  # fmt: skip
    key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    if (key.public_key().public_bytes(serialization.Encoding.DER, pub)
            != cert.public_key().public_bytes(serialization.Encoding.DER, pub)):  # fmt: skip
        raise PkiError(f"{key_path} is not the key of {cert_path}")
    return read_cert(cert_path, ca_cert)


def renew(directory: str | Path, cn: str, days: int = DEFAULT_CERT_DAYS) -> tuple[Path, Path]:
    """Re-issue ``cn`` with the same subjectAltNames, a new key and a new validity."""
    cert_path, _ = cert_paths(directory, cn)
    if not cert_path.is_file():
        raise PkiError(f"no certificate {cert_path} to renew (issue it first)")
    old = read_cert(cert_path)
    return issue(directory, cn, old.ips, old.dns, days)


def list_certs(directory: str | Path) -> list[CertInfo]:
    """The CA first, then every service certificate of ``directory`` by name."""
    x509 = _crypto()[0]
    d = Path(directory)
    ca_path = d / CA_CERT
    ca_cert = x509.load_pem_x509_certificate(ca_path.read_bytes()) if ca_path.is_file() else None
    out = [read_cert(ca_path)] if ca_cert is not None else []
    for path in sorted(d.glob("*.pem")):
        if path.name == CA_CERT:
            continue
        out.append(read_cert(path, ca_cert))
    return out


def devices_in(directory: str | Path) -> list[str]:
    """Device ids named by ``gateway-<dev>`` / ``assist-<dev>`` certificates in ``directory``."""
    found = set()
    for path in Path(directory).glob("*.pem"):
        for role in ("gateway-", "assist-"):
            if path.stem.startswith(role) and len(path.stem) > len(role):
                found.add(path.stem[len(role):])
    return sorted(found)


@dataclass(frozen=True)
class Pki:
    """A PKI directory and the identities issued in it (see :func:`throwaway_pki`)."""

    directory: Path
    identities: tuple[str, ...] = field(default=())

    @property
    def ca(self) -> Path:
        return self.directory / CA_CERT

    def paths(self, cn: str) -> tuple[Path, Path]:
        """``(cert, key)`` of ``cn``."""
        return cert_paths(self.directory, cn)

    def tls(self, cn: str):
        """:class:`wire.network.TlsSettings` of ``cn``."""
        from wire.network import TlsSettings

        cert, key = self.paths(cn)
        return TlsSettings(str(self.ca), str(cert), str(key))

    @property
    def model_signing_key(self) -> Path:
        """The learner's model-signing private key (``wire.model_signing``)."""
        from wire.model_signing import MODEL_SIGNING_KEY

        return self.directory / MODEL_SIGNING_KEY

    @property
    def model_verify_key(self) -> Path:
        """Its public key, which every assist verifies models with."""
        from wire.model_signing import MODEL_VERIFY_KEY

        return self.directory / MODEL_VERIFY_KEY

    def _model_key(self, cn: str) -> tuple[str, str, Path] | None:
        """(flag, env var, path) of the model key the service ``cn`` needs, if any: the learner
        signs, an assist verifies, nobody else holds either."""
        if cn == "learner":
            return "--model-signing-key", "REHAB_MODEL_SIGNING_KEY", self.model_signing_key
        if cn.startswith("assist-"):
            return "--model-verify-key", "REHAB_MODEL_VERIFY_KEY", self.model_verify_key
        return None

    def args(self, cn: str) -> list[str]:
        """``["--tls-ca", CA, "--tls-cert", CERT, "--tls-key", KEY]`` for a service's command
        line, plus ``--model-signing-key`` (learner) or ``--model-verify-key`` (assist-*)."""
        cert, key = self.paths(cn)
        out = ["--tls-ca", str(self.ca), "--tls-cert", str(cert), "--tls-key", str(key)]
        model = self._model_key(cn)
        return out + [model[0], str(model[2])] if model else out

    def env(self, cn: str) -> dict[str, str]:
        """``REHAB_TLS_CA/CERT/KEY`` of ``cn`` (for a service's environment), plus
        ``REHAB_MODEL_SIGNING_KEY`` (learner) or ``REHAB_MODEL_VERIFY_KEY`` (assist-*)."""
        cert, key = self.paths(cn)
        out = {"REHAB_TLS_CA": str(self.ca), "REHAB_TLS_CERT": str(cert), "REHAB_TLS_KEY": str(key)}
        model = self._model_key(cn)
        return {**out, model[1]: str(model[2])} if model else out


def throwaway_pki(directory: str | Path, identities: Sequence[str], *, clinic: str = "Throwaway",
                  ips: Sequence[str] = ("127.0.0.1",), dns: Sequence[str] = ("localhost",),
                  days: int = 7) -> Pki:  # fmt: skip
    """A fresh CA in ``directory`` plus one certificate per identity, all with ``ips``/``dns``
    as subjectAltNames (loopback by default), and a model-signing key pair. For tests and the
    demo, never for a clinic."""
    from wire.model_signing import make_signing_key

    d = Path(directory)
    make_ca(d, clinic, days=max(days, 1), overwrite=True)
    make_signing_key(d, rotate=True)
    for cn in identities:
        issue(d, cn, ips, dns, days)
    return Pki(d, tuple(identities))


# -- command line -------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``rehab pki init|issue|renew|list``."""
    sub = parser.add_subparsers(dest="pki_command", metavar="ACTION")
    p = sub.add_parser("init", help="create the clinic CA (ca.pem, ca.key)")
    p.add_argument("--dir", required=True, type=Path)
    p.add_argument("--clinic", default="Rehab clinic", help="organisation name in the CA")
    p.add_argument("--days", type=int, default=DEFAULT_CA_DAYS)
    p = sub.add_parser("issue", help="issue a service certificate signed by the CA")
    p.add_argument("--dir", required=True, type=Path)
    p.add_argument("--name", required=True,
                   help="common name = service identity: router, gateway-<device>, "
                        "assist-<device>, learner, api")
    p.add_argument("--ip", action="append", default=[], help="IP subjectAltName (repeatable)")
    p.add_argument("--dns", action="append", default=[], help="DNS subjectAltName (repeatable)")
    p.add_argument("--days", type=int, default=DEFAULT_CERT_DAYS)
    p = sub.add_parser("renew", help="re-issue a certificate (same name and SANs, new key and validity)")
    p.add_argument("--dir", required=True, type=Path)
    p.add_argument("--name", required=True)
    p.add_argument("--days", type=int, default=DEFAULT_CERT_DAYS)
    p = sub.add_parser("list", help="every certificate's name and expiry")
    p.add_argument("--dir", required=True, type=Path)
    p.add_argument("--warn-days", type=int, default=EXPIRY_WARNING_DAYS)
    p = sub.add_parser("model-key", help="make the learner's model-signing key pair (init makes one)")
    p.add_argument("--dir", required=True, type=Path)
    p.add_argument("--rotate", action="store_true",
                   help="replace an existing pair; the old public key is kept as model-signing.previous.pub")


def _print_list(directory: Path, warn_days: int) -> int:
    infos = list_certs(directory)
    if not infos:
        print(f"no certificates in {directory}", file=sys.stderr)
        return 1
    now = _now()
    flagged = 0
    for info in infos:
        left = info.days_left(now)
        if info.expired(now):
            flag = "EXPIRED"
        elif info.expiring(warn_days, now):
            flag = f"EXPIRES IN < {warn_days} DAYS"
        else:
            flag = "ok"
        if not info.signed_by_ca:
            flag += ", NOT SIGNED BY THIS CA"
        flagged += flag != "ok"
        sans = ",".join(info.ips + info.dns) or "-"
        kind = "CA " if info.is_ca else ""
        print(f"{kind}{info.cn:<24} expires {info.not_after:%Y-%m-%d %H:%M}Z "
              f"({left:7.1f} days)  SAN {sans}  {flag}")  # fmt: skip
    return 1 if flagged else 0


def _print_model_key(key: Path, pub: Path) -> None:
    from wire.model_signing import fingerprint, read_verify_keys

    print(f"model-signing key {fingerprint(read_verify_keys([pub])[0])}: {key} (mode 0600: the learner "
          f"only, REHAB_MODEL_SIGNING_KEY), {pub} (every assist, REHAB_MODEL_VERIFY_KEY)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Entry point of ``rehab pki``; exit 1 from ``list`` when a certificate needs attention."""
    from wire.model_signing import MODEL_SIGNING_KEY, MODEL_VERIFY_KEY, make_signing_key

    command = getattr(args, "pki_command", None)
    try:
        if command == "init":
            cert, key = make_ca(args.dir, args.clinic, args.days)
            print(f"CA created: {cert} (give it to every service), {key} (mode 0600: keep it "
                  "offline, it signs every identity)")  # fmt: skip
            if (args.dir / MODEL_SIGNING_KEY).exists():  # kept: rotating it is its own decision
                _print_model_key(args.dir / MODEL_SIGNING_KEY, args.dir / MODEL_VERIFY_KEY)
            else:
                _print_model_key(*make_signing_key(args.dir))
        elif command == "model-key":
            _print_model_key(*make_signing_key(args.dir, rotate=args.rotate))
        elif command == "issue":
            cert, key = issue(args.dir, args.name, args.ip, args.dns, args.days)
            print(f"issued {args.name}: {cert} and {key} (mode 0600)")
        elif command == "renew":
            cert, key = renew(args.dir, args.name, args.days)
            info = read_cert(cert)
            print(f"renewed {args.name}: {cert} and {key}, valid until {info.not_after:%Y-%m-%d}")
        elif command == "list":
            return _print_list(args.dir, args.warn_days)
        else:
            print("rehab pki: choose an action: init, issue, renew, list, model-key", file=sys.stderr)
            return 2
    except (PkiError, OSError) as exc:
        print(f"rehab pki {command}: {exc}", file=sys.stderr)
        return 2
    return 0
