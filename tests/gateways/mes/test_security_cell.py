"""The MES server's security on a real `cell run --sim`: identity through the capability chain,
trust on first use, and a `cell certs reject` that the running gateway ledgers and obeys."""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyAes256Sha256RsaPss
from asyncua.ua.uaerrors import UaStatusCodeError
from cryptography.x509.oid import ExtendedKeyUsageOID

from cell._certs import thumbprint_of
from tests.conftest import RunningCell

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[3]
VENDOR_URI = "urn:cell-supervisor:opcua:cell"
MACHINERY_URI = "http://opcfoundation.org/UA/Machinery/"


async def cell_cli(*args: str) -> tuple[int, str]:
    process = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "cell",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT,
        cwd=ROOT,
    )
    out, _ = await asyncio.wait_for(process.communicate(), timeout=60)
    return int(process.returncode or 0), out.decode()


async def ledger_actions(cell: RunningCell) -> list[dict[str, Any]]:
    code, out = await cell_cli(
        "audit", "export", "--format", "json", "--state-dir", cell.settings.state_dir
    )
    assert code == 0, out
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


async def client_for(cell: RunningCell, folder: Path, user: str, password: str) -> Client:
    uri = "urn:cell-tests:security-client"
    cert, key = folder / "client.der", folder / "client.pem"
    await setup_self_signed_certificate(
        key, cert, uri, "127.0.0.1", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "sec"}
    )
    client = Client(f"opc.tcp://127.0.0.1:{cell.settings.opcua_port}/", timeout=4)
    client.application_uri = uri
    await client.set_security(SecurityPolicyAes256Sha256RsaPss, str(cert), str(key))
    client.set_user(user)
    client.set_password(password)
    return client


async def vendor_stop(client: Client, cell: RunningCell) -> Any:
    uris = await client.get_namespace_array()
    vendor, machinery = uris.index(VENDOR_URI), uris.index(MACHINERY_URI)
    supervisor = await client.nodes.objects.get_child(
        [f"{machinery}:Machines", f"{vendor}:{cell.settings.cell_name}", f"{vendor}:Supervisor"]
    )
    return supervisor, vendor


async def test_security_on_a_running_sim_cell(running_cell: RunningCell, tmp_path: Path) -> None:
    cell = running_cell
    endpoints = await Client(
        f"opc.tcp://127.0.0.1:{cell.settings.opcua_port}/", timeout=4
    ).connect_and_get_server_endpoints()
    offered = {(e.SecurityPolicyUri.rsplit("#", 1)[-1], e.SecurityMode.name) for e in endpoints}
    assert offered == {
        ("None", "None_"),
        ("Basic256Sha256", "SignAndEncrypt"),
        ("Aes256_Sha256_RsaPss", "SignAndEncrypt"),
    }

    # A viewer logs in through the identity service (another process), reads, may not stop.
    client = await client_for(cell, tmp_path, "viewer", "viewer-sim")
    await client.connect()
    try:
        assert client.session_timeout == 60_000
        supervisor, vendor = await vendor_stop(client, cell)
        state = await supervisor.get_child(f"{vendor}:CellState")
        assert isinstance(await state.read_value(), str)
        with pytest.raises(UaStatusCodeError) as refused:
            await supervisor.call_method(f"{vendor}:Stop")
        assert ua.StatusCode(refused.value.code).name == "BadUserAccessDenied"
    finally:
        await client.disconnect()

    thumbprint = thumbprint_of((tmp_path / "client.der").read_bytes())
    code, out = await cell_cli("certs", "list", "--state-dir", cell.settings.state_dir)
    assert code == 0, out
    assert ["trusted", thumbprint] in [line.split()[:2] for line in out.splitlines()]

    # An administrator rejects it; the running gateway ledgers that and refuses the client.
    code, out = await cell_cli(
        "certs", "reject", thumbprint, "--state-dir", cell.settings.state_dir
    )
    assert code == 0, out
    again = await client_for(cell, tmp_path, "mes", "mes-sim")
    with pytest.raises(UaStatusCodeError) as untrusted:
        await again.connect()
    assert ua.StatusCode(untrusted.value.code).name == "BadCertificateUntrusted"

    wanted = {"opcua.cert_trusted_on_first_use", "opcua.session_activated", "opcua.cert_rejected"}
    for _ in range(60):  # the gateway looks at the outbox every 5 s
        entries = await ledger_actions(cell)
        if wanted <= {e["action"] for e in entries}:
            break
        await asyncio.sleep(0.5)
    actions = {e["action"]: e for e in entries}
    assert wanted <= set(actions), sorted(actions)
    assert actions["opcua.session_activated"]["person"] == "viewer"
    logins = [e for e in entries if e["action"] == "identity.login" and e["person"] == "viewer"]
    assert logins and logins[-1]["parameters"]["terminal"] == "opcua:127.0.0.1"


async def test_an_account_disabled_in_the_console_loses_its_open_opc_ua_session(
    running_cell: RunningCell, tmp_path: Path
) -> None:
    cell = running_cell
    client = await client_for(cell, tmp_path, "mes", "mes-sim")
    await client.connect()
    try:
        supervisor, vendor = await vendor_stop(client, cell)
        state = await supervisor.get_child(f"{vendor}:CellState")
        assert isinstance(await state.read_value(), str)

        def disable_mes() -> int:
            admin = cell.client("admin", "admin-sim")
            try:
                return admin.post("/api/users/mes/disable").status_code
            finally:
                admin.close()

        assert await asyncio.to_thread(disable_mes) == 200

        async def refused() -> bool:
            try:
                await state.read_value()
            except (UaStatusCodeError, ConnectionError, TimeoutError):
                return True
            return False

        # The gateway re-checks open password sessions every 5 s.
        for _ in range(40):
            if await refused():
                break
            await asyncio.sleep(0.5)
        else:
            pytest.fail("the disabled account's OPC UA session still reads after 20 s")
    finally:
        with contextlib.suppress(Exception):
            await client.disconnect()

    # Logging in again is refused too, and the ledger says whose session ended and why.
    again = await client_for(cell, tmp_path, "mes", "mes-sim")
    with pytest.raises(UaStatusCodeError):
        await again.connect()
    entries = await ledger_actions(cell)
    ended = [e for e in entries if e["action"] == "opcua.session_ended"]
    assert ended and ended[-1]["person"] == "mes"
    assert "disabled" in ended[-1]["parameters"]["reason"]
