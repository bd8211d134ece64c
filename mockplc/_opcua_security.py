"""The mock PLC's secured OPC UA endpoint: its own certificate, the clients it trusts, a user.

With `--opcua-security sign_and_encrypt` the endpoint offers Basic256Sha256 SignAndEncrypt only,
as a locked-down PLC would. Everything lives under the folder given by `--opcua-pki`:

- `own/server_cert.der` and `own/server_key.pem` (0600): made on first start, self-signed;
- `trusted/*.der`: client certificates it accepts (exact bytes). The launcher or a test
  writes the supervisor's PLC client certificate there; with `--opcua-trust-on-first-use` an
  unknown client certificate is filed there instead of refused (the sim's convenience).

A session is accepted only on a SignAndEncrypt channel whose client certificate is trusted
(asyncua opens a NoSecurity channel for anyone, for discovery, and would otherwise let a
session be made on it), and, with `--opcua-user-file`, only for that user and password.
The mock imports nothing of the supervisor: the paths come from its command line.
"""

from __future__ import annotations

import datetime
import hashlib
import hmac
import ipaddress
import logging
import os
import socket
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asyncua import Server, ua
from asyncua.common.utils import ServiceError
from asyncua.crypto.cert_gen import dump_private_key_as_pem, generate_private_key
from asyncua.crypto.permission_rules import User, UserRole
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

_log = logging.getLogger("mockplc.opcua")

APPLICATION_URI = "urn:cell-supervisor:mockplc"
_CERT_DAYS = 365


class MockSecurityError(Exception):
    """The secured endpoint cannot be set up (a bad user file, say); the message says why."""


@dataclass(frozen=True, slots=True)
class MockOpcUaSecurity:
    """How the mock's OPC UA endpoint is secured (`--opcua-security sign_and_encrypt`)."""

    pki_dir: Path
    trust_on_first_use: bool = False
    username: str = ""
    password: str = field(default="", repr=False)

    @property
    def certificate_path(self) -> Path:
        """The mock's own certificate (DER), for a client to trust."""
        return self.pki_dir / "own" / "server_cert.der"

    @property
    def key_path(self) -> Path:
        """The mock's private key (PEM, 0600)."""
        return self.pki_dir / "own" / "server_key.pem"

    @property
    def trusted_dir(self) -> Path:
        """Client certificates it accepts."""
        return self.pki_dir / "trusted"


def read_user_file(path: Path) -> tuple[str, str]:
    """User name (line 1) and password (line 2) of a 0600 file, as the gateway reads it."""
    info = path.stat()
    if info.st_mode & 0o077:
        raise MockSecurityError(
            f"{path} has mode {stat.S_IMODE(info.st_mode):04o}: it must be 0600"
        )
    lines = path.read_text().splitlines()
    if len(lines) < 2 or not lines[0].strip():
        raise MockSecurityError(f"{path}: expected a user name line and a password line")
    return lines[0].strip(), lines[1]


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(data)


def ensure_certificate(security: MockOpcUaSecurity, host: str) -> None:
    """Make the mock's key and self-signed certificate when they are missing."""
    for folder in (security.pki_dir, security.certificate_path.parent, security.trusted_dir):
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    if security.certificate_path.is_file() and security.key_path.is_file():
        return
    key = generate_private_key()
    name = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, "mock cell PLC"),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cell supervisor simulator"),
        ]
    )
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=_CERT_DAYS))
        .add_extension(
            x509.SubjectAlternativeName(_alt_names(host)),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=True,
                key_encipherment=True,
                data_encipherment=True,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_private(security.key_path, dump_private_key_as_pem(key))
    _write_private(security.certificate_path, cert.public_bytes(Encoding.DER))
    _log.info("created the mock PLC's OPC UA certificate in %s", security.certificate_path)


def _alt_names(host: str) -> list[x509.GeneralName]:
    """The application URI, this host's name (asyncua checks it) and the bind address."""
    names: list[x509.GeneralName] = [
        x509.UniformResourceIdentifier(APPLICATION_URI),
        x509.DNSName(socket.gethostname()),
    ]
    try:
        names.append(x509.IPAddress(ipaddress.ip_address(host)))
    except ValueError:
        names.append(x509.DNSName(host))
    return names


class ClientTrust:
    """The client certificates the mock accepts, by exact bytes; TOFU files new ones."""

    def __init__(self, security: MockOpcUaSecurity) -> None:
        self._security = security
        self.refused = 0

    def accepts(self, der: bytes) -> bool:
        """Whether a client with this certificate may have a session (TOFU files it)."""
        if not der:
            return False
        path = self._security.trusted_dir / f"{hashlib.sha256(der).hexdigest()}.der"
        # Any file name will do: whoever puts a certificate there need not name it by hash.
        if any(known.read_bytes() == der for known in self._security.trusted_dir.glob("*.der")):
            return True
        if self._security.trust_on_first_use:
            _write_private(path, der)
            _log.warning("trusted the client certificate %s on first use", path.stem)
            return True
        self.refused += 1
        _log.warning("refused the untrusted client certificate %s", path.stem)
        return False

    async def validate(self, cert: x509.Certificate, _description: Any) -> None:
        """asyncua's certificate validator hook, for the certificate given in CreateSession."""
        if not self.accepts(cert.public_bytes(Encoding.DER)):
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)


class SecureUsers:
    """Sessions only on a trusted certificate's channel; the one user, or anonymous if none."""

    def __init__(self, security: MockOpcUaSecurity, trust: ClientTrust) -> None:
        self._security = security
        self._trust = trust

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        # `certificate` is the channel's client certificate: none on a NoSecurity channel.
        if not self._trust.accepts(bytes(certificate or b"")):
            return None
        if not self._security.username:
            return User(role=UserRole.User) if username is None else None
        if username != self._security.username or password is None:
            return None
        given = password.encode() if isinstance(password, str) else bytes(password)
        if not hmac.compare_digest(given, self._security.password.encode()):
            return None
        return User(role=UserRole.User, name=username)


async def secure_server(server: Server, security: MockOpcUaSecurity, host: str) -> None:
    """Basic256Sha256 SignAndEncrypt only, the mock's certificate, trusted clients only."""
    ensure_certificate(security, host)
    await server.load_certificate(str(security.certificate_path))
    await server.load_private_key(str(security.key_path))
    await server.set_application_uri(APPLICATION_URI)
    trust = ClientTrust(security)
    server.iserver.user_manager = SecureUsers(security, trust)
    server.set_certificate_validator(trust.validate)
    server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
    token = ua.UserNameIdentityToken if security.username else ua.AnonymousIdentityToken
    server.set_identity_tokens([token])
