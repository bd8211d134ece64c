"""`cell certs init|list|trust|reject` end to end in a temporary state folder, and the config."""

from __future__ import annotations

import asyncio
import datetime
import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import NameOID

from cell import ConfigError, load_settings
from cell._certs import CertificateStore, thumbprint_of
from cell._types import AuditEntryDraft

ROOT = Path(__file__).resolve().parents[2]


def cell(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cell", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=ROOT,
    )


def client_certificate(folder: Path, name: str, *, pem: bool = False) -> Path:
    """A self-signed client certificate file, as an MES vendor would hand one over."""
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=30))
        .add_extension(
            x509.SubjectAlternativeName([x509.UniformResourceIdentifier(f"urn:test:{name}")]),
            critical=False,
        )
        .sign(key, hashes.SHA256())
    )
    path = folder / (f"{name}.pem" if pem else f"{name}.der")
    encoding = serialization.Encoding.PEM if pem else serialization.Encoding.DER
    path.write_bytes(cert.public_bytes(encoding))
    return path


def test_certs_init_list_trust_reject_end_to_end(tmp_path: Path) -> None:
    state = tmp_path / "state"
    store = CertificateStore(state)

    first = cell("certs", "init", "--state-dir", str(state), "--host", "mes-gw.plant.local")
    assert first.returncode == 0, first.stderr
    own = store.server_certificate()
    assert f"thumbprint (SHA-256): {own.thumbprint}" in first.stdout
    assert stat.S_IMODE(store.server_key_path.stat().st_mode) == 0o600
    cert = x509.load_der_x509_certificate(store.server_cert_path.read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "mes-gw.plant.local" in names.get_values_for_type(x509.DNSName)
    assert own.application_uri.startswith("urn:")

    again = cell("certs", "init", "--state-dir", str(state))
    assert again.returncode == 1
    assert "--force" in again.stderr
    assert store.server_certificate().thumbprint == own.thumbprint
    forced = cell("certs", "init", "--state-dir", str(state), "--force")
    assert forced.returncode == 0, forced.stderr
    assert store.server_certificate().thumbprint != own.thumbprint
    assert stat.S_IMODE(store.server_key_path.stat().st_mode) == 0o600

    empty = cell("certs", "list", "--state-dir", str(state))
    assert empty.returncode == 0
    assert "no client certificates" in empty.stdout

    # The server filed one it refused; another arrives as a PEM file from the MES vendor.
    refused = client_certificate(tmp_path, "scada-client")
    refused_thumb = thumbprint_of(refused.read_bytes())
    assert store.record_seen(refused.read_bytes(), "rejected")
    vendor = client_certificate(tmp_path, "mes-vendor", pem=True)

    listed = cell("certs", "list", "--state-dir", str(state))
    assert ["rejected", refused_thumb, "CN=scada-client"] in [
        line.split()[:3] for line in listed.stdout.splitlines()
    ]

    by_file = cell("certs", "trust", str(vendor), "--state-dir", str(state))
    assert by_file.returncode == 0, by_file.stderr
    by_thumb = cell("certs", "trust", refused_thumb[:10].upper(), "--state-dir", str(state))
    assert by_thumb.returncode == 0, by_thumb.stderr
    assert store.state_of(refused_thumb) == "trusted"
    assert not (store.rejected_dir / f"{refused_thumb}.der").exists()

    listed = cell("certs", "list", "--state-dir", str(state)).stdout.splitlines()
    trusted_lines = [line for line in listed if line.startswith("trusted")]
    assert len(trusted_lines) == 2
    assert any("CN=mes-vendor" in line and ".." in line for line in trusted_lines)

    rejected = cell("certs", "reject", refused_thumb, "--state-dir", str(state))
    assert rejected.returncode == 0, rejected.stderr
    assert store.state_of(refused_thumb) == "rejected"

    unknown = cell("certs", "reject", "0123456789abcdef", "--state-dir", str(state))
    assert unknown.returncode == 1
    assert "no certificate" in unknown.stderr
    nonsense = cell("certs", "trust", "not-a-thumbprint", "--state-dir", str(state))
    assert nonsense.returncode == 1
    assert "not a thumbprint" in nonsense.stderr

    # Three changes wait in the outbox for the MES gateway to ledger, oldest first.
    changes = store.pending_changes()
    assert [c.action for c in changes] == [
        "opcua.cert_trusted",
        "opcua.cert_trusted",
        "opcua.cert_rejected",
    ]
    assert all(c.by.startswith("cli:") for c in changes)

    from gateways.mes._truststore import ledger_trust_changes

    ledger: list[AuditEntryDraft] = []

    async def record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    assert asyncio.run(ledger_trust_changes(store, record)) == 3
    assert [e.parameters["thumbprint"] for e in ledger][1:] == [refused_thumb, refused_thumb]
    assert store.pending_changes() == []
    assert asyncio.run(ledger_trust_changes(store, record)) == 0


def test_a_ledger_failure_keeps_the_change_in_the_outbox(tmp_path: Path) -> None:
    store = CertificateStore(tmp_path)
    store.trust(str(client_certificate(tmp_path, "one")))

    async def broken(draft: AuditEntryDraft) -> int:
        raise RuntimeError("ledger down")

    from gateways.mes._truststore import ledger_trust_changes

    with pytest.raises(RuntimeError):
        asyncio.run(ledger_trust_changes(store, broken))
    assert len(store.pending_changes()) == 1


def test_certificate_users_in_the_config(tmp_path: Path) -> None:
    config = tmp_path / "cell.toml"
    thumbprint = "AB:" + "cd" * 31
    config.write_text(
        f'[mes.certificate_users]\n"{thumbprint}" = {{ name = "line2", role = "viewer" }}\n'
    )
    settings = load_settings(config, {})
    assert json.loads(settings.mes_certificate_users_json) == {
        "ab" + "cd" * 31: {"name": "line2", "role": "viewer"}
    }


@pytest.mark.parametrize(
    ("text", "complaint"),
    [
        ("[mes]\nusers = 1\n", "only a [mes.certificate_users] table"),
        ('[mes.certificate_users]\n"CN=mes" = { name = "x", role = "mes" }\n', "thumbprint"),
        (
            '[mes.certificate_users]\n"' + "ab" * 32 + '" = { name = "x", role = "admin" }\n',
            "mes or viewer only",
        ),
        (
            '[mes.certificate_users]\n"' + "ab" * 32 + '" = { name = "x", role = "mes", y = 1 }\n',
            "expected",
        ),
    ],
)
def test_bad_certificate_users_are_refused(tmp_path: Path, text: str, complaint: str) -> None:
    config = tmp_path / "cell.toml"
    config.write_text(text)
    with pytest.raises(ConfigError, match=complaint.replace("[", r"\[").replace("]", r"\]")):
        load_settings(config, {})
