"""`cell certs ... --plc`: the PLC link's client certificate and the PLC certificates it pins."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

from cell._certs import CertificateStore, PlcCertificateStore

ROOT = Path(__file__).resolve().parents[2]


def _certs(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "cell", "certs", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


def test_init_plc_client_list_and_trust_a_plc_certificate(tmp_path: Path) -> None:
    state = str(tmp_path / "state")
    made = _certs("init", "--plc-client", "--state-dir", state)
    assert made.returncode == 0, made.stderr
    store = PlcCertificateStore(Path(state))
    assert stat.S_IMODE(store.client_key_path.stat().st_mode) == 0o600
    assert store.client_certificate().application_uri.endswith(":cell-supervisor:plc-client")
    assert not CertificateStore(Path(state)).has_server_certificate()  # the MES one is apart
    again = _certs("init", "--plc-client", "--state-dir", state)
    assert again.returncode == 1 and "--force" in again.stderr
    # A PLC certificate file (any certificate will do here) is pinned and listed.
    plc_cert = tmp_path / "plc.der"
    plc_cert.write_bytes(store.client_cert_path.read_bytes())
    trusted = _certs("trust", "--plc", str(plc_cert), "--state-dir", state)
    assert trusted.returncode == 0, trusted.stderr
    assert store.trusted_count() == 1
    listing = _certs("list", "--plc", "--state-dir", state)
    assert listing.stdout.splitlines()[0].startswith("client ")
    assert "trusted " in listing.stdout
    # The change waits in the MES store's outbox, which the MES gateway ledgers.
    changes = CertificateStore(Path(state)).pending_changes()
    assert [c.action for c in changes] == ["opcua.plc_cert_trusted"]
