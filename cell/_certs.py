"""The OPC UA trust store of a cell, and `cell certs init|list|trust|reject`.

Everything lives under `<state_dir>/opcua/pki/` (folders 0700):

- `own/server_cert.der` and `own/server_key.pem` (0600): the MES server's application
  certificate and private key, made by `cell certs init` (RSA 2048, SHA-256, two years; the
  subject alternative names carry the application URI, this host's names and 127.0.0.1).
- `trusted/<sha256>.der`: client application certificates the MES server accepts.
- `rejected/<sha256>.der`: ones it refused; outside `--sim` an unknown client certificate lands
  here, so an administrator can read it with `cell certs list` and trust it by its thumbprint.
- `changes/`: an outbox. The ledger has one writer and the command line holds no capability, so
  `cell certs trust|reject` writes each change here as a JSON file; the MES gateway copies them
  into the audit ledger (at start and every few seconds) and deletes each one it has copied.

The OPC UA PLC link has a store of its own under `<state_dir>/opcua/plc-pki/`
(`PlcCertificateStore`, the `--plc` flag of every `cell certs` command): its client certificate,
made by `cell certs init --plc-client` (apart from the MES server's, so each is renewed and
trusted on its own), and the PLC server certificates it pins; its changes share the outbox.

The operator console's HTTPS pair (`cell certs init --web`, under `<state_dir>/web/tls/`) is
made by `cell/_webtls.py`; it is no OPC UA certificate and has no trust store.

Only the `cryptography` package is used here: protocol libraries stay inside `gateways/`.
A certificate is named by the SHA-256 of its DER bytes, in lower-case hex ("thumbprint").
"""

from __future__ import annotations

import argparse
import datetime
import getpass
import hashlib
import ipaddress
import json
import os
import re
import socket
import stat
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

EXIT_OK: Final = 0
EXIT_REFUSED: Final = 1
EXIT_USAGE: Final = 2
DEFAULT_STATE_DIR: Final = ".cell-sim"
SERVER_CERT_DAYS: Final = 730
_THUMBPRINT = re.compile(r"[0-9a-f]{64}")
_MIN_PREFIX = 8
# A certificate file bigger than this is not a certificate.
_MAX_CERT_BYTES = 64 * 1024


class CertificateError(Exception):
    """A trust-store request cannot be carried out; the message says why, for a person."""


@dataclass(frozen=True, slots=True)
class CertificateInfo:
    """One certificate as `cell certs list` shows it."""

    thumbprint: str
    subject: str
    not_before: datetime.datetime
    not_after: datetime.datetime
    application_uri: str
    state: str  # "trusted", "rejected" or "own"

    def valid_at(self, when: datetime.datetime) -> bool:
        """Whether `when` lies inside the certificate's validity period."""
        return self.not_before <= when <= self.not_after


@dataclass(frozen=True, slots=True)
class TrustChange:
    """A change made from the command line, waiting in the outbox for the ledger."""

    path: Path
    action: str  # "opcua.cert_trusted" or "opcua.cert_rejected"
    thumbprint: str
    subject: str
    by: str
    at_ns: int


def thumbprint_of(der: bytes) -> str:
    """The SHA-256 of a certificate's DER bytes, lower-case hex."""
    return hashlib.sha256(der).hexdigest()


def normalize_thumbprint(text: str) -> str:
    """A thumbprint as typed (colons, spaces, upper case allowed) in its one spelling."""
    return re.sub(r"[\s:]", "", text).lower()


def load_certificate_bytes(data: bytes) -> x509.Certificate:
    """A certificate from DER or PEM bytes; CertificateError when it is neither."""
    try:
        if data.lstrip().startswith(b"-----BEGIN"):
            return x509.load_pem_x509_certificate(data)
        return x509.load_der_x509_certificate(data)
    except ValueError as err:
        raise CertificateError(f"not an X.509 certificate (DER or PEM): {err}") from err


def describe(cert: x509.Certificate, state: str) -> CertificateInfo:
    """The facts of a certificate that a person checks before trusting it."""
    der = cert.public_bytes(serialization.Encoding.DER)
    return CertificateInfo(
        thumbprint=thumbprint_of(der),
        subject=cert.subject.rfc4514_string(),
        not_before=cert.not_valid_before_utc,
        not_after=cert.not_valid_after_utc,
        application_uri=application_uri_of(cert),
        state=state,
    )


def application_uri_of(cert: x509.Certificate) -> str:
    """The first URI of the subject alternative names (OPC UA's application URI), or ''."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return ""
    uris = san.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else ""


def default_application_uri() -> str:
    """The MES server's application URI for a new certificate: unique per host."""
    return f"urn:{socket.gethostname()}:cell-supervisor:mes"


def _os_user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return f"uid{os.getuid()}"


def _write_private(path: Path, data: bytes) -> None:
    """Write a file readable by its owner only, replacing any old one atomically."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        give_to_folder_owner(tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def give_to_folder_owner(path: Path) -> None:
    """As root, give what a command just wrote into a service's folder to that service's user
    (the folder's owner), so the running service can read it: `cell certs trust` while the MES
    server runs as cell-mes, say. Not root, or a folder of root's: nothing to do."""
    if os.geteuid() != 0:
        return
    folder = path.parent.stat()
    if folder.st_uid != 0:
        os.lchown(path, folder.st_uid, folder.st_gid)


def create_application_certificate(
    cert_path: Path,
    key_path: Path,
    *,
    common_name: str,
    application_uri: str,
    hostnames: Iterable[str] = (),
    usages: Iterable[x509.ObjectIdentifier] = (ExtendedKeyUsageOID.SERVER_AUTH,),
    now: datetime.datetime | None = None,
    days: int = SERVER_CERT_DAYS,
) -> CertificateInfo:
    """Make a new RSA 2048 key (0600) and a self-signed OPC UA application certificate.

    The subject alternative names carry the application URI, this host's names, `hostnames`
    and 127.0.0.1; `usages` are the extended key usages (server and/or client auth).
    """
    start = now or datetime.datetime.now(datetime.UTC)
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    names = _dedupe([socket.gethostname(), "localhost", *hostnames])
    alt_names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri)]
    for name in names:
        try:
            alt_names.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            alt_names.append(x509.DNSName(name))
    if "127.0.0.1" not in names:
        alt_names.append(x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "cell supervisor"),
        ]
    )
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        # A little slack before now, so a peer whose clock lags a minute accepts it.
        .not_valid_before(start - datetime.timedelta(minutes=5))
        .not_valid_after(start + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(alt_names), critical=False)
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
        .add_extension(x509.ExtendedKeyUsage(list(usages)), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
    )
    cert = builder.sign(key, hashes.SHA256())
    key_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    _write_private(key_path, key_pem)
    _write_private(cert_path, cert.public_bytes(serialization.Encoding.DER))
    return describe(cert, "own")


def read_private_text(path: Path, what: str) -> str:
    """The text of a secret file that only its owner may read (mode 0600 or stricter).

    CertificateError, naming `what` and the fix, when it is missing, not a regular file, or
    readable or writable by group or others. The content is never part of a message.
    """
    try:
        info = path.stat()
    except FileNotFoundError as err:
        raise CertificateError(f"{what} {path} does not exist") from err
    if not stat.S_ISREG(info.st_mode):
        raise CertificateError(f"{what} {path} is not a regular file")
    if info.st_mode & 0o077:
        raise CertificateError(
            f"{what} {path} has mode {stat.S_IMODE(info.st_mode):04o}: it must be readable by "
            f"its owner only (chmod 600 {path})"
        )
    if info.st_size > _MAX_CERT_BYTES:
        raise CertificateError(f"{what} {path} is too big")
    return path.read_text()


class CertificateStore:
    """The files of the trust store of one state folder. Synchronous: the CLI uses it directly."""

    # The ledger actions of `trust` and `reject`: "<prefix>_trusted", "<prefix>_rejected".
    action_prefix = "opcua.cert"

    def __init__(self, state_dir: Path) -> None:
        self.root = Path(state_dir) / "opcua" / "pki"
        self.own_dir = self.root / "own"
        self.trusted_dir = self.root / "trusted"
        self.rejected_dir = self.root / "rejected"
        self.changes_dir = self.root / "changes"
        self.server_cert_path = self.own_dir / "server_cert.der"
        self.server_key_path = self.own_dir / "server_key.pem"

    def ensure_folders(self) -> None:
        """Create the folders (0700) that are missing."""
        self.root.mkdir(mode=0o700, parents=True, exist_ok=True)
        for folder in (self.own_dir, self.trusted_dir, self.rejected_dir, self.changes_dir):
            if not folder.exists():
                folder.mkdir(mode=0o700, parents=True)
                give_to_folder_owner(folder)

    # -- the server's own certificate ----------------------------------------------------

    def has_server_certificate(self) -> bool:
        """Whether both the certificate and its key exist."""
        return self.server_cert_path.is_file() and self.server_key_path.is_file()

    def create_server_certificate(
        self,
        *,
        application_uri: str,
        hostnames: Iterable[str] = (),
        force: bool = False,
        now: datetime.datetime | None = None,
        days: int = SERVER_CERT_DAYS,
    ) -> CertificateInfo:
        """Make a new key and self-signed application certificate; refuse to replace one."""
        if not force and (self.server_cert_path.exists() or self.server_key_path.exists()):
            raise CertificateError(
                f"a server certificate already exists in {self.own_dir}; "
                "use --force to replace it (clients that trusted it must trust the new one)"
            )
        self.ensure_folders()
        return create_application_certificate(
            self.server_cert_path,
            self.server_key_path,
            common_name="cell supervisor MES server",
            application_uri=application_uri,
            hostnames=hostnames,
            usages=(ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH),
            now=now,
            days=days,
        )

    def server_certificate(self) -> CertificateInfo:
        """The server's own certificate; CertificateError when there is none."""
        if not self.server_cert_path.is_file():
            raise CertificateError(
                f"no server certificate in {self.own_dir}: run `cell certs init`"
            )
        return describe(load_certificate_bytes(self.server_cert_path.read_bytes()), "own")

    # -- client certificates -----------------------------------------------------------

    def state_of(self, thumbprint: str) -> str | None:
        """'trusted', 'rejected' or None for a certificate never seen."""
        if (self.trusted_dir / f"{thumbprint}.der").is_file():
            return "trusted"
        if (self.rejected_dir / f"{thumbprint}.der").is_file():
            return "rejected"
        return None

    def is_trusted(self, der: bytes) -> bool:
        """Whether exactly these certificate bytes are in trusted/ (never by name alone)."""
        path = self.trusted_dir / f"{thumbprint_of(der)}.der"
        try:
            return path.read_bytes() == der
        except FileNotFoundError:
            return False

    def record_seen(self, der: bytes, state: str) -> bool:
        """File a certificate the server met under trusted/ or rejected/; True when new there."""
        folder = self.trusted_dir if state == "trusted" else self.rejected_dir
        self.ensure_folders()
        path = folder / f"{thumbprint_of(der)}.der"
        if path.is_file():
            return False
        _write_private(path, der)
        return True

    def listing(self) -> list[CertificateInfo]:
        """Every trusted and rejected client certificate, trusted first, by subject."""
        found: list[CertificateInfo] = []
        for state, folder in (("trusted", self.trusted_dir), ("rejected", self.rejected_dir)):
            if not folder.is_dir():
                continue
            infos = []
            for path in sorted(folder.glob("*.der")):
                try:
                    infos.append(describe(load_certificate_bytes(path.read_bytes()), state))
                except CertificateError:
                    continue  # a stray file: `list` shows certificates only
            found.extend(sorted(infos, key=lambda i: (i.subject, i.thumbprint)))
        return found

    def _find(self, text: str, folders: tuple[Path, ...]) -> Path:
        wanted = normalize_thumbprint(text)
        if not re.fullmatch(r"[0-9a-f]+", wanted) or len(wanted) < _MIN_PREFIX:
            raise CertificateError(
                f"{text!r} is not a thumbprint: give the SHA-256 shown by `cell certs list` "
                f"(at least its first {_MIN_PREFIX} hex digits)"
            )
        matches = sorted(
            {p for folder in folders if folder.is_dir() for p in folder.glob(f"{wanted}*.der")}
        )
        if not matches:
            raise CertificateError(f"no certificate with thumbprint {wanted} in the trust store")
        if len({p.stem for p in matches}) > 1:
            raise CertificateError(f"thumbprint {wanted} is ambiguous: give more digits")
        return matches[0]

    def trust(self, thumbprint_or_file: str, *, by: str = "", now_ns: int = 0) -> CertificateInfo:
        """Trust a rejected certificate (by thumbprint) or a certificate file; record the change."""
        self.ensure_folders()
        candidate = Path(thumbprint_or_file)
        if candidate.is_file():
            if candidate.stat().st_size > _MAX_CERT_BYTES:
                raise CertificateError(f"{candidate} is too big to be a certificate")
            cert = load_certificate_bytes(candidate.read_bytes())
            der = cert.public_bytes(serialization.Encoding.DER)
        else:
            source = self._find(thumbprint_or_file, (self.rejected_dir, self.trusted_dir))
            der = source.read_bytes()
            cert = load_certificate_bytes(der)
        thumbprint = thumbprint_of(der)
        if self.is_trusted(der):
            return describe(cert, "trusted")
        _write_private(self.trusted_dir / f"{thumbprint}.der", der)
        (self.rejected_dir / f"{thumbprint}.der").unlink(missing_ok=True)
        info = describe(cert, "trusted")
        self._note_change(f"{self.action_prefix}_trusted", info, by, now_ns)
        return info

    def reject(self, thumbprint: str, *, by: str = "", now_ns: int = 0) -> CertificateInfo:
        """Stop trusting a certificate (it moves to rejected/); record the change."""
        self.ensure_folders()
        source = self._find(thumbprint, (self.trusted_dir, self.rejected_dir))
        der = source.read_bytes()
        info = describe(load_certificate_bytes(der), "rejected")
        if source.parent == self.rejected_dir:
            return info
        _write_private(self.rejected_dir / source.name, der)
        source.unlink()
        self._note_change(f"{self.action_prefix}_rejected", info, by, now_ns)
        return info

    # -- the outbox of command-line changes ---------------------------------------------

    def _note_change(self, action: str, info: CertificateInfo, by: str, now_ns: int) -> None:
        at_ns = now_ns or time.time_ns()
        body = {
            "action": action,
            "thumbprint": info.thumbprint,
            "subject": info.subject,
            "by": by or f"cli:{_os_user()}",
            "at_ns": at_ns,
        }
        name = f"{at_ns:020d}-{info.thumbprint[:16]}-{action.rsplit('_', 1)[-1]}.json"
        _write_private(self.changes_dir / name, json.dumps(body, sort_keys=True).encode())

    def pending_changes(self) -> list[TrustChange]:
        """The command line's changes not yet copied into the ledger, oldest first."""
        if not self.changes_dir.is_dir():
            return []
        changes = []
        for path in sorted(self.changes_dir.glob("*.json")):
            try:
                body = json.loads(path.read_text())
                changes.append(
                    TrustChange(
                        path=path,
                        action=str(body["action"]),
                        thumbprint=str(body["thumbprint"]),
                        subject=str(body["subject"]),
                        by=str(body["by"]),
                        at_ns=int(body["at_ns"]),
                    )
                )
            except (OSError, ValueError, KeyError, TypeError):
                # Kept, not dropped: a broken entry is still ledgered, as what it is.
                changes.append(TrustChange(path, "opcua.cert_change_unreadable", "", "", "", 0))
        return changes

    def mark_ledgered(self, change: TrustChange) -> None:
        """The ledger holds this change now; forget it here."""
        change.path.unlink(missing_ok=True)


class PlcCertificateStore(CertificateStore):
    """The PLC link's own certificate and the PLC server certificates it trusts.

    Under `<state_dir>/opcua/plc-pki/`: `own/client_cert.der` and `own/client_key.pem` (0600),
    the supervisor's OPC UA client certificate for the PLC session (`cell certs init
    --plc-client`); `trusted/<sha256>.der`, the PLC certificates the link accepts (pinned by
    their exact bytes); `rejected/`, ones it refused, to trust with `cell certs trust --plc`.
    Trust changes go to the MES store's outbox, so one service ledgers them all.
    """

    action_prefix = "opcua.plc_cert"

    def __init__(self, state_dir: Path) -> None:
        super().__init__(state_dir)
        self.changes_dir = self.root / "changes"  # the MES store's outbox, before re-rooting
        self.root = Path(state_dir) / "opcua" / "plc-pki"
        self.own_dir = self.root / "own"
        self.trusted_dir = self.root / "trusted"
        self.rejected_dir = self.root / "rejected"
        self.client_cert_path = self.own_dir / "client_cert.der"
        self.client_key_path = self.own_dir / "client_key.pem"

    def has_client_certificate(self) -> bool:
        """Whether both the client certificate and its key exist."""
        return self.client_cert_path.is_file() and self.client_key_path.is_file()

    def create_client_certificate(
        self,
        *,
        application_uri: str,
        force: bool = False,
        now: datetime.datetime | None = None,
        days: int = SERVER_CERT_DAYS,
    ) -> CertificateInfo:
        """Make the PLC client's key and self-signed certificate; refuse to replace one."""
        if not force and (self.client_cert_path.exists() or self.client_key_path.exists()):
            raise CertificateError(
                f"a PLC client certificate already exists in {self.own_dir}; use --force to "
                "replace it (the PLC must then trust the new one)"
            )
        self.ensure_folders()
        return create_application_certificate(
            self.client_cert_path,
            self.client_key_path,
            common_name="cell supervisor PLC client",
            application_uri=application_uri,
            usages=(ExtendedKeyUsageOID.CLIENT_AUTH,),
            now=now,
            days=days,
        )

    def client_certificate(self) -> CertificateInfo:
        """The PLC client's own certificate; CertificateError when there is none."""
        if not self.client_cert_path.is_file():
            raise CertificateError(
                f"no PLC client certificate in {self.own_dir}: run `cell certs init --plc-client`"
            )
        return describe(load_certificate_bytes(self.client_cert_path.read_bytes()), "own")

    def trusted_count(self) -> int:
        """How many PLC certificates are trusted."""
        return sum(1 for info in self.listing() if info.state == "trusted")


def default_plc_client_uri() -> str:
    """The PLC client's application URI for a new certificate: unique per host."""
    return f"urn:{socket.gethostname()}:cell-supervisor:plc-client"


def _dedupe(names: Iterable[str]) -> list[str]:
    seen: list[str] = []
    for name in names:
        # Wildcard addresses never name this host in a certificate.
        if name and name not in seen and name not in {"0.0.0.0", "::"}:  # allow-bind
            seen.append(name)
    return seen


# ----------------------------------------------------------------------------- command line


def add_certs_commands(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse.ArgumentParser:
    """Add `certs init|list|trust|reject` to a parser's subcommands; return its parser."""
    certs = subparsers.add_parser(
        "certs",
        help="the MES OPC UA server's certificate and the client certificates it trusts; "
        "the console's HTTPS pair (init --web)",
        description="Manage the OPC UA trust store under <state-dir>/opcua/pki. Changes to "
        "trust are copied into the audit ledger by the MES gateway when it next looks "
        "(within seconds when it runs, at its next start otherwise). "
        "Exit status: 0 done, 1 refused, 2 usage error.",
    )
    commands = certs.add_subparsers(dest="certs_command", metavar="{init,list,trust,reject}")
    commands.required = True
    init = commands.add_parser("init", help="create the server's certificate and private key")
    init.add_argument("--force", action="store_true", help="replace an existing certificate")
    init.add_argument(
        "--host",
        dest="hosts",
        action="append",
        default=[],
        help="a host name or address clients use to reach the server; repeat for several",
    )
    init.add_argument(
        "--application-uri",
        default="",
        help="default urn:<host>:cell-supervisor:mes (with --plc-client: ...:plc-client)",
    )
    init.add_argument(
        "--web",
        action="store_true",
        help="the operator console's HTTPS certificate and key (ECDSA P-256, self-signed) in "
        "<state-dir>/web/tls, for [web] tls_cert and tls_key",
    )
    init.add_argument(
        "--config",
        type=Path,
        default=None,
        help="with --web: take the state directory and the [web] host from this config file",
    )
    commands.add_parser("list", help="the trusted and rejected client certificates")
    trust = commands.add_parser("trust", help="trust a rejected certificate or a certificate file")
    trust.add_argument(
        "certificate", help="thumbprint (from `cell certs list`) or a .der/.pem file"
    )
    reject = commands.add_parser("reject", help="stop trusting a certificate")
    reject.add_argument("thumbprint")
    for parser in commands.choices.values():
        parser.add_argument(
            "--plc-client",
            "--plc",
            dest="plc",
            action="store_true",
            help="the OPC UA PLC link's store (<state-dir>/opcua/plc-pki): its client "
            "certificate (init) and the PLC server certificates it trusts",
        )
    for parser in (certs, *commands.choices.values()):
        parser.add_argument(
            "--state-dir",
            type=Path,
            default=argparse.SUPPRESS,
            help=f"state directory (default {DEFAULT_STATE_DIR})",
        )
    return certs


def _when(moment: datetime.datetime) -> str:
    return moment.strftime("%Y-%m-%d %H:%M:%SZ")


def run_certs_command(args: argparse.Namespace) -> int:
    """Run a parsed `certs` command; 0 done, 1 refused, 2 usage error; never a traceback."""
    if getattr(args, "config", None) is not None and not getattr(args, "web", False):
        print("cell certs: --config is for --web", file=sys.stderr)
        return EXIT_USAGE
    if getattr(args, "web", False):
        if getattr(args, "plc", False) or args.application_uri:
            print("cell certs: --web makes the console's pair alone", file=sys.stderr)
            return EXIT_USAGE
        from cell._webtls import run_web_init

        return run_web_init(args)
    state_dir = Path(getattr(args, "state_dir", None) or DEFAULT_STATE_DIR)
    if getattr(args, "plc", False):
        return _run_plc_command(args, PlcCertificateStore(state_dir))
    store = CertificateStore(state_dir)
    try:
        if args.certs_command == "init":
            info = store.create_server_certificate(
                application_uri=args.application_uri or default_application_uri(),
                hostnames=args.hosts,
                force=args.force,
            )
            print(f"server certificate created in {store.own_dir} (key file mode 0600)")
            print(f"  thumbprint (SHA-256): {info.thumbprint}")
            print(f"  subject: {info.subject}")
            print(f"  application URI: {info.application_uri}")
            print(f"  valid until: {_when(info.not_after)}")
            return EXIT_OK
        if args.certs_command == "list":
            return _print_listing(store)
        if args.certs_command == "trust":
            info = store.trust(args.certificate)
            print(f"trusted {info.thumbprint} ({info.subject}); the change goes to the ledger")
            return EXIT_OK
        if args.certs_command == "reject":
            info = store.reject(args.thumbprint)
            print(f"rejected {info.thumbprint} ({info.subject}); the change goes to the ledger")
            return EXIT_OK
    except CertificateError as err:
        print(f"cell certs: {err}", file=sys.stderr)
        return EXIT_REFUSED
    except OSError as err:
        print(f"cell certs: error: {err}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"cell certs: unknown command {args.certs_command}", file=sys.stderr)
    return EXIT_USAGE


def _print_listing(store: CertificateStore) -> int:
    now = datetime.datetime.now(datetime.UTC)
    if store.has_server_certificate():
        own = store.server_certificate()
        print(f"{'server':<9}{own.thumbprint}  {own.subject}  until {_when(own.not_after)}")
    else:
        print(f"{'server':<9}(none: run `cell certs init`)")
    listing = store.listing()
    if not listing:
        print("no client certificates trusted or rejected yet")
    for info in listing:
        expired = "" if info.valid_at(now) else "  (NOT VALID NOW)"
        print(
            f"{info.state:<9}{info.thumbprint}  {info.subject}  "
            f"{_when(info.not_before)} .. {_when(info.not_after)}"
            f"  uri={info.application_uri or '-'}{expired}"
        )
    return EXIT_OK


def _run_plc_command(args: argparse.Namespace, store: PlcCertificateStore) -> int:
    """`cell certs ... --plc`: the PLC link's client certificate and trusted PLC certificates."""
    try:
        if args.certs_command == "init":
            if args.hosts:
                print("cell certs: --host is for the MES server certificate", file=sys.stderr)
                return EXIT_USAGE
            info = store.create_client_certificate(
                application_uri=args.application_uri or default_plc_client_uri(),
                force=args.force,
            )
            print(f"PLC client certificate created in {store.own_dir} (key file mode 0600)")
            print(f"  thumbprint (SHA-256): {info.thumbprint}")
            print(f"  application URI: {info.application_uri}")
            print(f"  valid until: {_when(info.not_after)}")
            print(f"  make the PLC trust {store.client_cert_path}")
            return EXIT_OK
        if args.certs_command == "list":
            if store.has_client_certificate():
                own = store.client_certificate()
                print(f"{'client':<9}{own.thumbprint}  {own.subject}  until {_when(own.not_after)}")
            else:
                print(f"{'client':<9}(none: run `cell certs init --plc-client`)")
            listing = store.listing()
            if not listing:
                print("no PLC certificates trusted or rejected yet")
            for info in listing:
                print(
                    f"{info.state:<9}{info.thumbprint}  {info.subject}  "
                    f"until {_when(info.not_after)}  uri={info.application_uri or '-'}"
                )
            return EXIT_OK
        if args.certs_command == "trust":
            info = store.trust(args.certificate)
            print(f"trusted PLC certificate {info.thumbprint} ({info.subject})")
            return EXIT_OK
        if args.certs_command == "reject":
            info = store.reject(args.thumbprint)
            print(f"rejected PLC certificate {info.thumbprint} ({info.subject})")
            return EXIT_OK
    except (CertificateError, OSError) as err:
        print(f"cell certs: {err}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"cell certs: unknown command {args.certs_command}", file=sys.stderr)
    return EXIT_USAGE
