"""The console over HTTPS, for real: `cell certs init --web` makes the pair, `cell run --sim`
with `[web] tls_cert` and `tls_key` serves the login page on 127.0.0.1 to a client that trusts
only that certificate, the session cookie is Secure, and plain HTTP gets nothing."""

from __future__ import annotations

import ssl
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from cell import Settings
from tests.conftest import ROOT, start_cell


def _init_web_pair(state_dir: Path) -> tuple[Path, Path]:
    """Run the real command line, as an administrator would."""
    done = subprocess.run(
        [sys.executable, "-m", "cell", "certs", "init", "--web", "--state-dir", str(state_dir)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr
    assert "SHA-256 fingerprint:" in done.stdout
    folder = state_dir / "web" / "tls"
    return folder / "cert.pem", folder / "key.pem"


def test_the_console_serves_https_with_the_pair_of_certs_init_web(
    sim_settings: Settings, tmp_path: Path
) -> None:
    state = Path(sim_settings.state_dir)
    cert, key = _init_web_pair(state)
    config = tmp_path / "cell.toml"
    config.write_text(f'[web]\ntls_cert = "{cert}"\ntls_key = "{key}"\n')
    with start_cell(sim_settings, tmp_path / "cell-run.log", ["--config", str(config)]) as cell:
        # Trusts nothing but the console's own certificate, and checks the name (127.0.0.1).
        trust = ssl.create_default_context(cafile=str(cert))
        url = f"https://127.0.0.1:{sim_settings.web_port}"
        with httpx.Client(base_url=url, verify=trust, timeout=5.0) as client:
            page = client.get("/login")
            assert page.status_code == 200
            assert "<form" in page.text and "password" in page.text
            login = client.post(
                "/api/session", json={"username": "viewer", "password": "viewer-sim"}
            )
            assert login.status_code == 200, login.text
            assert "secure" in login.headers["set-cookie"].lower()
        # Plain HTTP on the same port gets no page at all.
        with pytest.raises(httpx.TransportError):
            httpx.get(f"http://127.0.0.1:{sim_settings.web_port}/login", timeout=5.0)
        # And a client that does not trust the certificate refuses it.
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            httpx.get(f"{url}/login", timeout=5.0)
        assert cell.process.poll() is None
