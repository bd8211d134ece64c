"""A flood of wrong passwords for `mes` cannot lock out the real MES, on a real `cell run --sim`:
failed logins are limited per source (a client certificate at an address over OPC UA, an address
over HTTP), so 200 guesses from one client certificate and 200 at the console's login from one
address lock those sources only, and the MES, with its own certificate, logs in at once."""

from __future__ import annotations

import asyncio
import contextlib
import re
import time
from pathlib import Path

import httpx
import pytest
from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.ua.uaerrors import UaStatusCodeError
from cryptography.x509.oid import ExtendedKeyUsageOID

from cell._certs import thumbprint_of
from cell.audit import ledger_paths, search
from tests.conftest import RunningCell, wait_for
from tests.gateways.mes.mes_support import connect

pytestmark = pytest.mark.timeout(240)

GUESSES = 200
CHANNELS = 4  # concurrent guessing sessions, each sending its share of activations in turn
HTTP_CONCURRENCY = 20


async def _guesser(cell: RunningCell, folder: Path) -> tuple[Client, str]:
    """A client with a certificate of its own (trusted on first use in --sim), not the MES's."""
    uri = "urn:cell-tests:guesser"
    cert, key = folder / "guesser.der", folder / "guesser.pem"
    await setup_self_signed_certificate(
        key, cert, uri, "127.0.0.1", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "guesser"}
    )
    client = Client(f"opc.tcp://127.0.0.1:{cell.settings.opcua_port}/", timeout=4)
    client.application_uri = uri
    await client.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key))
    return client, thumbprint_of(cert.read_bytes())


async def _guess_over_opcua(cell: RunningCell, folder: Path, guesses: list[str]) -> list[str]:
    """One secure channel and session with the guesser's certificate, ActivateSession with each
    password in turn; the status code of each refusal."""
    client, _ = await _guesser(cell, folder)
    await client.connect_socket()
    answers = []
    try:
        await client.send_hello()
        await client.open_secure_channel()
        await client.create_session()
        for password in guesses:
            try:
                await client.activate_session(username="mes", password=password)
                answers.append("Good")
            except UaStatusCodeError as err:
                answers.append(ua.StatusCode(err.code).name)
    finally:
        with contextlib.suppress(Exception):
            await client.close_session()
        with contextlib.suppress(Exception):
            await client.close_secure_channel()
        client.disconnect_socket()
    return answers


async def _mes_logs_in(cell: RunningCell) -> float:
    """The real MES, with its own certificate and the right password: seconds to a stored job."""
    started = time.monotonic()
    async with connect(cell) as mes:
        state = await mes.cell.get_child(f"{mes.ns['urn:cell-supervisor:opcua:cell']}:Supervisor")
        assert state is not None
    return time.monotonic() - started


def _failed_logins(cell: RunningCell, source_prefix: str) -> list[str]:
    records = search(ledger_paths(cell.settings.state_dir).db, limit=100_000)
    return [
        str(r.parameters["reason"])
        for r in records
        if r.action == "identity.login_failed"
        and r.person == "mes"
        and str(r.parameters.get("source", "")).startswith(source_prefix)
    ]


async def test_guesses_from_one_certificate_and_one_address_never_lock_out_the_mes(
    running_cell: RunningCell, tmp_path: Path
) -> None:
    cell = running_cell
    # -- 200 wrong passwords for mes over OPC UA, from one client certificate -------------------
    await _guesser(cell, tmp_path)  # made once, so every channel shows the same certificate
    share = GUESSES // CHANNELS
    started = time.monotonic()
    answers = await asyncio.gather(
        *(
            _guess_over_opcua(cell, tmp_path, [f"guess-{c}-{n}" for n in range(share)])
            for c in range(CHANNELS)
        )
    )
    opcua_s = time.monotonic() - started
    flat = [a for channel in answers for a in channel]
    assert len(flat) == GUESSES and set(flat) == {"BadUserAccessDenied"}, set(flat)

    # The real MES, with its own certificate, from the same address, logs in right after.
    mes_s = await _mes_logs_in(cell)
    assert mes_s < 10, f"the MES took {mes_s:.1f} s to log in"

    thumbprint = thumbprint_of((tmp_path / "guesser.der").read_bytes())
    guesser_source = f"opcua:{thumbprint[:16]}@127.0.0.1"
    reasons = _failed_logins(cell, guesser_source)
    assert len(reasons) == GUESSES, "every guess reached the identity service and its ledger"
    assert 1 <= reasons.count("wrong_password") <= 5, "the source was held back, not checked"
    # The guesser's certificate is held back even with the right password; the account is not.
    client, _ = await _guesser(cell, tmp_path)
    client.set_user("mes")
    client.set_password("mes-sim")
    with pytest.raises(UaStatusCodeError) as held:
        await client.connect()
    assert ua.StatusCode(held.value.code).name == "BadUserAccessDenied"

    # -- 200 wrong passwords for mes at the console's login, from one address ------------------
    limit = asyncio.Semaphore(HTTP_CONCURRENCY)
    async with httpx.AsyncClient(base_url=cell.base_url, timeout=10.0) as stranger:

        async def guess(n: int) -> int:
            async with limit:
                response = await stranger.post(
                    "/api/session", json={"username": "mes", "password": f"guess-{n}"}
                )
                return response.status_code

        started = time.monotonic()
        statuses = await asyncio.gather(*(guess(n) for n in range(GUESSES)))
        http_s = time.monotonic() - started
    assert set(statuses) <= {401, 429} and statuses.count(429) >= GUESSES - 5, statuses
    mes_after_http_s = await _mes_logs_in(cell)
    assert mes_after_http_s < 10, f"the MES took {mes_after_http_s:.1f} s to log in"
    # A person at another address logs in to the console at once.
    panel = httpx.AsyncHTTPTransport(local_address="127.0.0.2")
    async with httpx.AsyncClient(base_url=cell.base_url, timeout=10.0, transport=panel) as op1:
        response = await op1.post("/api/session", json={"username": "op1", "password": "op1-sim"})
        assert response.status_code == 200, response.text
    assert len(_failed_logins(cell, "http:127.0.0.1")) == GUESSES

    # -- the log: a line per source per minute with counts, not one per guess ------------------
    def refusal_lines() -> list[str]:
        return re.findall(r"source (\S+) refused (\d+) login", cell.log_path.read_text())

    wait_for(lambda: refusal_lines(), 10, what="the refusals in the log")
    lines = refusal_lines()
    for source in (guesser_source, "http:127.0.0.1"):
        mine = [int(count) for name, count in lines if name == source]
        assert 1 <= len(mine) <= 2, (source, lines)
    print(
        f"OPC UA: {GUESSES} guesses in {opcua_s:.2f} s, MES logged in after {mes_s:.2f} s; "
        f"HTTP: {GUESSES} guesses in {http_s:.2f} s, MES logged in after {mes_after_http_s:.2f} s"
    )
