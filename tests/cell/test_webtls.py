"""The console's TLS settings and `cell certs init --web`: a console off the loopback refuses to
start without TLS and names the setting; a pair is used only when it is whole, private and a
pair. No test here opens a socket."""

from __future__ import annotations

import ipaddress
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from cell import ConfigError, Settings, load_settings
from cell._cli import main
from cell._webtls import create_web_certificate, fingerprint_of, is_loopback_host
from tests.conftest import ROOT

# Documentation addresses (RFC 5737): nothing is ever sent to them; only the config is read.
OPERATOR_NETWORK_HOST = "192.0.2.20"


@pytest.fixture
def pair(tmp_path: Path) -> tuple[Path, Path]:
    """A console pair made as `cell certs init --web` makes it."""
    made = create_web_certificate(tmp_path / "state", hostnames=[OPERATOR_NETWORK_HOST])
    return made.cert_path, made.key_path


def _load(tmp_path: Path, web: str, *, sim: bool = False) -> Settings:
    config = tmp_path / "cell.toml"
    config.write_text(f"[web]\n{web}\n")
    return load_settings(config, {"sim": sim})


def _refusal(tmp_path: Path, web: str) -> str:
    with pytest.raises(ConfigError) as refused:
        _load(tmp_path, web)
    message = str(refused.value)
    assert "\n" not in message  # one line, for `cell run: ...`
    return message


def test_a_console_off_the_loopback_without_tls_is_refused_naming_the_setting(
    tmp_path: Path,
) -> None:
    message = _refusal(tmp_path, f'host = "{OPERATOR_NETWORK_HOST}"')
    assert f"[web] host {OPERATOR_NETWORK_HOST} is not a loopback address" in message
    assert "[web] tls_cert and tls_key" in message
    assert "cell certs init --web" in message
    assert "[web] tls_in_front = true" in message


def test_a_host_name_and_the_wildcard_count_as_off_the_loopback(tmp_path: Path) -> None:
    assert "tls_cert" in _refusal(tmp_path, 'host = "console.plant.example"')
    assert "tls_cert" in _refusal(tmp_path, 'host = "0.0.0.0"')  # allow-bind: never bound here


@pytest.mark.parametrize("host", ["127.0.0.1", "127.3.2.1", "::1", "localhost", "LOCALHOST"])
def test_a_console_on_the_loopback_needs_no_tls(tmp_path: Path, host: str) -> None:
    assert is_loopback_host(host)
    settings = _load(tmp_path, f'host = "{host}"')
    assert settings.web_host == host


@pytest.mark.parametrize("host", ["192.0.2.20", "::ffff:127.0.0.1", "10.0.0.1", "local", ""])
def test_anything_else_is_not_the_loopback(host: str) -> None:
    assert not is_loopback_host(host)


def test_the_sim_console_off_the_loopback_is_allowed_without_tls(tmp_path: Path) -> None:
    settings = _load(tmp_path, f'host = "{OPERATOR_NETWORK_HOST}"', sim=True)
    assert settings.web_host == OPERATOR_NETWORK_HOST


def test_a_proxy_that_terminates_tls_in_front_is_accepted(tmp_path: Path) -> None:
    settings = _load(tmp_path, f'host = "{OPERATOR_NETWORK_HOST}"\ntls_in_front = true')
    assert settings.web_tls_in_front is True


def test_a_certificate_and_its_key_are_accepted(tmp_path: Path, pair: tuple[Path, Path]) -> None:
    cert, key = pair
    settings = _load(
        tmp_path, f'host = "{OPERATOR_NETWORK_HOST}"\ntls_cert = "{cert}"\ntls_key = "{key}"'
    )
    assert (settings.web_tls_cert, settings.web_tls_key) == (
        str(cert),
        str(key),
    )


@pytest.mark.parametrize("given", ["tls_cert", "tls_key"])
def test_only_one_of_the_pair_is_refused(
    tmp_path: Path, pair: tuple[Path, Path], given: str
) -> None:
    path = pair[0] if given == "tls_cert" else pair[1]
    missing = "tls_key" if given == "tls_cert" else "tls_cert"
    message = _refusal(tmp_path, f'{given} = "{path}"')
    assert f"[web] {given} is set but [web] {missing} is not" in message


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_a_key_others_may_read_is_refused(
    tmp_path: Path, pair: tuple[Path, Path], mode: int
) -> None:
    cert, key = pair
    key.chmod(mode)
    message = _refusal(tmp_path, f'tls_cert = "{cert}"\ntls_key = "{key}"')
    assert f"[web] tls_key {key} has mode {mode:04o}" in message
    assert f"chmod 600 {key}" in message


def test_missing_files_are_refused_saying_how_to_make_them(tmp_path: Path) -> None:
    cert, key = tmp_path / "nope.pem", tmp_path / "nope.key"
    message = _refusal(tmp_path, f'tls_cert = "{cert}"\ntls_key = "{key}"')
    assert f"[web] tls_cert {cert} does not exist" in message
    assert "cell certs init --web" in message


def test_a_key_that_is_not_the_certificates_is_refused(
    tmp_path: Path, pair: tuple[Path, Path]
) -> None:
    other = create_web_certificate(tmp_path / "other")
    message = _refusal(tmp_path, f'tls_cert = "{pair[0]}"\ntls_key = "{other.key_path}"')
    assert "are not a certificate and its private key" in message


def test_an_encrypted_key_is_refused_without_asking_for_a_passphrase(
    tmp_path: Path, pair: tuple[Path, Path]
) -> None:
    cert, key = pair
    loaded = serialization.load_pem_private_key(key.read_bytes(), password=None)
    key.write_bytes(
        loaded.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.BestAvailableEncryption(b"secret"),
        )
    )
    message = _refusal(tmp_path, f'tls_cert = "{cert}"\ntls_key = "{key}"')
    assert f"[web] tls_key {key} is encrypted" in message


def test_a_file_that_is_no_certificate_is_refused(tmp_path: Path, pair: tuple[Path, Path]) -> None:
    message = _refusal(tmp_path, f'tls_cert = "{pair[1]}"\ntls_key = "{pair[1]}"')
    assert "is not a PEM certificate" in message


_BLIND_ROOT_CHECK = """
from cell import load_settings
from cell._webtls import WebTlsUnreadable, check_web_tls_files
settings = load_settings(None, {"web_host": HOST, "web_tls_cert": CERT, "web_tls_key": KEY})
print("accepted", settings.web_tls_cert)
try:
    check_web_tls_files(CERT, KEY)
except WebTlsUnreadable as err:
    print("unreadable", err)
"""


@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None,
    reason="needs root and setpriv to run the check as a root without CAP_DAC_*",
)
def test_a_launcher_that_may_not_read_the_pair_leaves_the_check_to_the_console(
    pair: tuple[Path, Path],
) -> None:
    # The launcher runs as root without CAP_DAC_OVERRIDE or CAP_DAC_READ_SEARCH (deploy/), so
    # it cannot look into the console user's 0700 folder; the web service runs the same check
    # as that user before it serves (web/_service.py), and refuses there in one line.
    cert, key = pair
    os.chown(cert.parent, 65534, 65534)
    script = f"HOST, CERT, KEY = {OPERATOR_NETWORK_HOST!r}, {str(cert)!r}, {str(key)!r}\n"
    done = subprocess.run(
        [
            "setpriv",
            "--bounding-set=-dac_override,-dac_read_search",
            "--inh-caps=-all",
            sys.executable,
            "-c",
            script + _BLIND_ROOT_CHECK,
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr
    accepted, unreadable = done.stdout.strip().splitlines()
    assert accepted == f"accepted {cert}"
    assert unreadable.startswith("unreadable [web] tls_cert/tls_key:")
    assert unreadable.endswith("permission denied")


# ------------------------------------------------------------------ cell certs init --web


def test_certs_init_web_makes_a_private_pair_for_the_configured_host(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state"
    config = tmp_path / "cell.toml"
    config.write_text(f'state_dir = "{state}"\n[web]\nhost = "{OPERATOR_NETWORK_HOST}"\n')
    assert main(["certs", "init", "--web", "--config", str(config), "--host", "panel-7"]) == 0
    out = capsys.readouterr().out
    cert_path, key_path = state / "web" / "tls" / "cert.pem", state / "web" / "tls" / "key.pem"
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
    assert stat.S_IMODE(key_path.parent.stat().st_mode) == 0o700
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    assert isinstance(cert.public_key(), ec.EllipticCurvePublicKey)
    assert cert.public_key().curve.name == "secp256r1"  # type: ignore[union-attr]
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    addresses = san.get_values_for_type(x509.IPAddress)
    assert ipaddress.ip_address(OPERATOR_NETWORK_HOST) in addresses
    assert ipaddress.ip_address("127.0.0.1") in addresses
    assert {"panel-7", "localhost"} <= set(san.get_values_for_type(x509.DNSName))
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    # It says where it wrote the pair, its fingerprint, and the lines for the config.
    fingerprint = fingerprint_of(cert.public_bytes(serialization.Encoding.DER))
    assert f"SHA-256 fingerprint: {fingerprint}" in out
    assert f'tls_cert = "{cert_path.resolve()}"' in out
    assert f'tls_key = "{key_path.resolve()}"' in out
    # What it printed is what the config check accepts.
    config.write_text(config.read_text() + f'tls_cert = "{cert_path}"\ntls_key = "{key_path}"\n')
    assert load_settings(config, {}).web_tls_cert == str(cert_path)


def test_certs_init_web_never_replaces_a_pair_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state"
    args = ["certs", "init", "--web", "--state-dir", str(state)]
    assert main(args) == 0
    cert_path = state / "web" / "tls" / "cert.pem"
    first = cert_path.read_bytes()
    capsys.readouterr()
    assert main(args) == 1
    assert "already exists" in capsys.readouterr().err
    assert cert_path.read_bytes() == first
    assert main([*args, "--force"]) == 0
    assert cert_path.read_bytes() != first
    assert stat.S_IMODE((state / "web" / "tls" / "key.pem").stat().st_mode) == 0o600


def test_certs_init_web_keeps_the_key_private_whatever_the_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        made = create_web_certificate(tmp_path / "state")
    finally:
        os.umask(old)
    assert stat.S_IMODE(made.key_path.stat().st_mode) == 0o600
    assert stat.S_IMODE(made.cert_path.stat().st_mode) == 0o644


def test_certs_init_web_is_the_consoles_pair_alone(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = str(tmp_path / "state")
    assert main(["certs", "init", "--web", "--plc-client", "--state-dir", state]) == 2
    assert main(["certs", "init", "--config", str(tmp_path / "x.toml"), "--state-dir", state]) == 2
    assert "--config is for --web" in capsys.readouterr().err
