"""TLS for the operator console: its self-signed pair (`cell certs init --web`) and the checks
`[web] tls_cert` / `[web] tls_key` must pass before the console may start.

The pair lives under `<state_dir>/web/tls/` (folder 0700): `cert.pem` (0644, it is public: hand
it to the operators' browsers as the certificate to trust) and `key.pem` (0600). The key is
ECDSA P-256: small, fast, and it leaves no RSA key-exchange cipher to negotiate.

Outside `--sim` a console bound to anything but a loopback address must speak TLS itself or sit
behind a reverse proxy that does (`[web] tls_in_front = true`): a password or a session cookie
never crosses a network in clear.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import ipaddress
import os
import socket
import ssl
import stat
import sys
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from cell._certs import (
    DEFAULT_STATE_DIR,
    EXIT_OK,
    EXIT_REFUSED,
    CertificateError,
    read_private_text,
)

# Under 825 days, the longest validity Apple's TLS clients accept for any server certificate.
WEB_CERT_DAYS: Final = 730
_MAX_PEM_BYTES = 64 * 1024
# Addresses that never leave this machine: a console bound to one needs no TLS of its own.
_LOOPBACK_NAMES = frozenset({"localhost", "localhost."})


class WebTlsError(Exception):
    """The console's TLS files cannot be used; the message names the setting and the fix."""


class WebTlsUnreadable(WebTlsError):
    """This process may not look at the pair (a launcher without CAP_DAC_READ_SEARCH, the files
    in the console user's own 0700 folder): the console checks it again as its own user."""


@dataclass(frozen=True, slots=True)
class WebCertificate:
    """The console's certificate as `cell certs init --web` reports it."""

    cert_path: Path
    key_path: Path
    fingerprint_sha256: str  # colon-separated upper-case hex, as browsers show it
    names: tuple[str, ...]  # the subject alternative names
    not_after: datetime.datetime


def web_tls_dir(state_dir: Path) -> Path:
    """Where `cell certs init --web` writes the console's pair."""
    return Path(state_dir) / "web" / "tls"


def is_loopback_host(host: str) -> bool:
    """Whether a bind address stays on this machine: 127.0.0.0/8, ::1 or localhost."""
    if host.lower() in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve to anything


def fingerprint_of(der: bytes) -> str:
    """The SHA-256 of a certificate's DER bytes as browsers show it (AB:CD:...)."""
    digest = hashlib.sha256(der).hexdigest().upper()
    return ":".join(digest[i : i + 2] for i in range(0, len(digest), 2))


def check_web_tls_files(cert: str, key: str) -> None:
    """Refuse (WebTlsError, one line) a pair the console could not serve or should not trust.

    Both or neither; the certificate a readable PEM certificate; the key a regular file that
    only its owner may read, not encrypted (the console starts unattended), and the pair's.
    """
    if bool(cert) != bool(key):
        given, missing = ("tls_cert", "tls_key") if cert else ("tls_key", "tls_cert")
        raise WebTlsError(
            f"[web] {given} is set but [web] {missing} is not: give both the certificate and "
            "its private key, or neither"
        )
    if not cert:
        return
    cert_path, key_path = Path(cert), Path(key)
    try:
        _check_pair(cert_path, key_path)
    except PermissionError as err:
        raise WebTlsUnreadable(
            f"[web] tls_cert/tls_key: {err.filename}: permission denied"
        ) from err


def _check_pair(cert_path: Path, key_path: Path) -> None:
    for setting, path in (("tls_cert", cert_path), ("tls_key", key_path)):
        # exists() raises PermissionError when a folder on the way may not be searched.
        if not path.exists():
            raise WebTlsError(
                f"[web] {setting} {path} does not exist (`cell certs init --web` makes a pair)"
            )
    info = cert_path.stat()
    if not stat.S_ISREG(info.st_mode) or info.st_size > _MAX_PEM_BYTES:
        raise WebTlsError(f"[web] tls_cert {cert_path} is not a PEM certificate file")
    try:
        x509.load_pem_x509_certificate(cert_path.read_bytes())
    except ValueError as err:
        raise WebTlsError(f"[web] tls_cert {cert_path} is not a PEM certificate") from err
    try:
        key_text = read_private_text(key_path, "[web] tls_key")
    except CertificateError as err:
        raise WebTlsError(str(err)) from err
    if "ENCRYPTED" in key_text:
        raise WebTlsError(
            f"[web] tls_key {key_path} is encrypted: the console starts unattended, so its key "
            "is protected by its file mode (0600) instead of a passphrase"
        )
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        # The callback is never reached for an unencrypted key; it keeps OpenSSL from
        # prompting on a terminal for one that slipped past the check above.
        context.load_cert_chain(cert_path, key_path, password=_no_passphrase)
    except (ssl.SSLError, ValueError) as err:
        raise WebTlsError(
            f"[web] tls_cert {cert_path} and tls_key {key_path} are not a certificate and its "
            f"private key: {getattr(err, 'reason', None) or err}"
        ) from err


def _no_passphrase() -> bytes:
    raise ValueError("the key is encrypted")


def create_web_certificate(
    state_dir: Path,
    *,
    hostnames: Iterable[str] = (),
    force: bool = False,
    now: datetime.datetime | None = None,
    days: int = WEB_CERT_DAYS,
) -> WebCertificate:
    """Make the console's ECDSA P-256 key (0600) and self-signed certificate; refuse to replace.

    The subject alternative names carry `hostnames` (the console's bind address first), this
    host's name, localhost, 127.0.0.1 and ::1.
    """
    folder = web_tls_dir(state_dir)
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    if not force and (cert_path.exists() or key_path.exists()):
        raise CertificateError(
            f"a console certificate already exists in {folder}; use --force to replace it "
            "(browsers that trusted it must trust the new one)"
        )
    start = now or datetime.datetime.now(datetime.UTC)
    names = _names([*hostnames, socket.gethostname(), "localhost", "127.0.0.1", "::1"])
    alt_names: list[x509.GeneralName] = []
    for name in names:
        try:
            alt_names.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            alt_names.append(x509.DNSName(name))
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, names[0]),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cell supervisor console"),
        ]
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        # A little slack before now, so a panel PC whose clock lags a minute accepts it.
        .not_valid_before(start - datetime.timedelta(minutes=5))
        .not_valid_after(start + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(alt_names), critical=False)
        # A leaf, not a CA: browsers refuse a CA certificate as a server's own.
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
        .sign(key, hashes.SHA256())
    )
    folder.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    folder.mkdir(mode=0o700, exist_ok=True)
    key_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    _write_file(key_path, key_pem, 0o600)
    _write_file(cert_path, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return WebCertificate(
        cert_path=cert_path,
        key_path=key_path,
        fingerprint_sha256=fingerprint_of(cert.public_bytes(serialization.Encoding.DER)),
        names=tuple(names),
        not_after=cert.not_valid_after_utc,
    )


def _write_file(path: Path, data: bytes, mode: int) -> None:
    """Write a file with `mode` from its first byte, replacing any old one atomically."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.chmod(tmp, mode)  # the umask may have taken bits off a public certificate
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def _names(candidates: Iterable[str]) -> list[str]:
    names: list[str] = []
    for name in candidates:
        name = name.strip().strip("[]")
        # Wildcard addresses never name this host in a certificate.
        if name and name not in names and name not in {"0.0.0.0", "::"}:  # allow-bind
            names.append(name)
    return names


# ----------------------------------------------------------------------------- command line


def _configured_web(config: Path | None) -> tuple[str | None, str | None]:
    """The state_dir and [web] host of a config file, read as written (no other checks: the
    file may name the very pair this command is about to make)."""
    if config is None:
        return None, None
    try:
        data = tomllib.loads(config.read_text())
    except FileNotFoundError as err:
        raise CertificateError(f"config file {config} does not exist") from err
    except tomllib.TOMLDecodeError as err:
        raise CertificateError(f"config file {config} is not valid TOML: {err}") from err
    state_dir = data.get("state_dir")
    web = data.get("web", {})
    host = web.get("host") if isinstance(web, dict) else None
    return (
        state_dir if isinstance(state_dir, str) else None,
        host if isinstance(host, str) else None,
    )


def run_web_init(args: argparse.Namespace) -> int:
    """`cell certs init --web`: make the console's pair and say where it is and how to use it."""
    try:
        config_state, config_host = _configured_web(getattr(args, "config", None))
        state_arg = getattr(args, "state_dir", None)
        state_dir = Path(state_arg or config_state or DEFAULT_STATE_DIR)
        hosts = [*([config_host] if config_host else []), *args.hosts]
        made = create_web_certificate(state_dir, hostnames=hosts, force=args.force)
    except (CertificateError, OSError) as err:
        print(f"cell certs: {err}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"console certificate created in {made.cert_path.parent} (key file mode 0600)")
    print(f"  certificate: {made.cert_path}")
    print(f"  private key: {made.key_path}")
    print(f"  SHA-256 fingerprint: {made.fingerprint_sha256}")
    print(f"  names: {', '.join(made.names)}")
    print(f"  valid until: {made.not_after:%Y-%m-%d %H:%M:%SZ}")
    print("  serve it with, in the config's [web] section:")
    print(f'    tls_cert = "{made.cert_path.resolve()}"')
    print(f'    tls_key = "{made.key_path.resolve()}"')
    print("  and have the operators' browsers trust the certificate (compare the fingerprint)")
    return EXIT_OK
