"""Hostile strings from the plant network on a real `cell run --sim`: a Store with a 1 MB
JobOrderID, a login with a 1 MB user name, a client certificate with a 100 KB subject.

Each used to end in a log line over 64 KiB, which killed the launcher's log pump; the MES gateway
then blocked in its next log write and answered nothing, and SIGTERM no longer stopped the cell.
After each here, a fresh MES client connects, browses and stores within 5 s; at the end SIGTERM
stops the whole cell within 10 s, cleanly. The tests share one cell and run in file order.
"""

from __future__ import annotations

import datetime
import json
import os
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.ua.uaerrors import UaError
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from cell._logpump import LINE_BYTES
from gateways.mes._transport import REQUEST_BYTES
from tests.cell_flow import ledger
from tests.conftest import RunningCell, make_sim_settings, start_cell, wait_for
from tests.gateways.mes.mes_support import (
    ISA95_URI,
    JOBS_URI,
    MACHINERY_URI,
    RS_OK,
    VENDOR_URI,
    comments,
    connect,
    job_order,
    make_client,
    return_status,
)

pytestmark = pytest.mark.timeout(240)
MEGABYTE = 1_000_000
HOSTILE_URI = "urn:cell-tests:hostile-client"
# What the server's transport takes in one 64 KiB chunk: an OpenSecureChannel carries the
# client's certificate whole, so a 100 KB subject does not get past it. This one does (a
# 62.8 KB certificate), and its subject, 62,000 commas each escaped twice (RFC 4514, then
# JSON), made a 186 KB log line before the cut.
LARGEST_SUBJECT_COMMAS = 62_000


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One sim cell for the module; the last test stops it."""
    folder = tmp_path_factory.mktemp("hostile")
    with start_cell(make_sim_settings(folder / "state"), folder / "cell-run.log") as running:
        yield running


def _certificate(folder: Path, subject_commas: int) -> tuple[Path, Path]:
    """A client certificate whose subject is that many commas (the issuer short, so the
    certificate is barely bigger than its subject)."""
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    short = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "hostile")])
    subject = x509.Name(
        [*short, x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, "," * subject_commas)]
    )
    now = datetime.datetime.now(datetime.UTC)
    usage = x509.KeyUsage(
        digital_signature=True,
        content_commitment=True,
        key_encipherment=True,
        data_encipherment=True,
        key_agreement=False,
        key_cert_sign=False,
        crl_sign=False,
        encipher_only=False,
        decipher_only=False,
    )
    names = [x509.UniformResourceIdentifier(HOSTILE_URI), x509.DNSName(socket.gethostname())]
    certificate = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(short)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    cert, pem = folder / f"subject-{subject_commas}.der", folder / f"subject-{subject_commas}.pem"
    cert.write_bytes(certificate.public_bytes(serialization.Encoding.DER))
    pem.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.TraditionalOpenSSL,
            serialization.NoEncryption(),
        )
    )
    return cert, pem


async def _hostile_client(
    cell: RunningCell, folder: Path, subject_commas: int, user: str, password: str
) -> Client:
    cert, key = _certificate(folder, subject_commas)
    client = Client(f"opc.tcp://127.0.0.1:{cell.settings.opcua_port}/", timeout=4)
    client.application_uri = HOSTILE_URI
    await client.set_security(
        SecurityPolicyBasic256Sha256,
        str(cert),
        str(key),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )
    client.set_user(user)
    client.set_password(password)
    return client


async def _a_fresh_mes_connects_browses_and_stores(cell: RunningCell, job_id: str) -> float:
    """What the real MES does next; returns how long it took (the issue allows 5 s)."""
    started = time.monotonic()
    client = await make_client(cell)
    await client.connect()
    try:
        uris = await client.get_namespace_array()
        machinery, jobs = uris.index(MACHINERY_URI), uris.index(JOBS_URI)
        control = await client.nodes.objects.get_child(
            [
                f"{machinery}:Machines",
                f"{uris.index(VENDOR_URI)}:{cell.settings.cell_name}",
                f"{machinery}:MachineryBuildingBlocks",
                f"{jobs}:JobManagement",
                f"{jobs}:JobOrderControl",
            ]
        )
        store = await control.get_child(f"{uris.index(ISA95_URI)}:Store")
        request = ua.CallMethodRequest(
            ObjectId=control.nodeid,
            MethodId=store.nodeid,
            InputArguments=[ua.Variant(job_order(job_id)), comments()],
        )
        result = (await client.uaclient.call([request]))[0]
        assert result.StatusCode.is_good(), result.StatusCode
        assert return_status(result) == RS_OK
    finally:
        await client.disconnect()
    return time.monotonic() - started


def _log_lines(cell: RunningCell) -> Iterator[tuple[str, str]]:
    for path in sorted((Path(cell.settings.state_dir) / "logs").glob("*.jsonl")):
        for line in path.read_text().splitlines():
            yield path.name, line


def _every_log_line_is_bounded_json(cell: RunningCell) -> None:
    for name, line in _log_lines(cell):
        assert len(line.encode()) <= LINE_BYTES, f"{name}: a line of {len(line)} chars"
        assert isinstance(json.loads(line), dict), f"{name}: {line[:200]}"


def _gateway_logged(cell: RunningCell, needle: str) -> str | None:
    """The last message the MES gateway logged that holds `needle`."""
    found = None
    for name, line in _log_lines(cell):
        msg = str(json.loads(line).get("msg"))
        if name == "gateways.mes.jsonl" and needle in msg:
            found = msg
    return found


async def test_a_store_with_a_megabyte_job_order_id(cell: RunningCell) -> None:
    # load_data_type_definitions once, so job_order() has the ISA-95 types for the fresh client.
    async with connect(cell) as mes:
        started = time.monotonic()
        try:
            result = await mes.store(job_order("J" * MEGABYTE))
        except UaError as refused:  # a transport limit may refuse it before our code
            answer = f"refused: {refused}"
        else:
            assert not (result.StatusCode.is_good() and return_status(result) == RS_OK)
            answer = f"{result.StatusCode.name}, ReturnStatus {return_status(result):#x}"
        assert time.monotonic() - started < 4, f"answered late: {answer}"
        assert not any(len(entry.JobOrder.JobOrderID) > 1_000 for entry in await mes.job_list())
    assert await _a_fresh_mes_connects_browses_and_stores(cell, "AFTER-STORE") < 5
    _every_log_line_is_bounded_json(cell)


async def test_a_request_past_the_request_limit_is_refused_whole(cell: RunningCell) -> None:
    # The server sends lists of up to 19 MiB, but buffers no request past REQUEST_BYTES: a
    # peer cannot make it hold 19 MiB per connection before it has even logged in.
    async with connect(cell) as mes:
        with pytest.raises(UaError) as refused:
            await mes.store(job_order("J" * (REQUEST_BYTES + 1)))
        assert "BadRequestTooLarge" in str(refused.value), refused.value
    assert await _a_fresh_mes_connects_browses_and_stores(cell, "AFTER-LARGE-REQUEST") < 5
    _every_log_line_is_bounded_json(cell)


async def test_a_login_with_a_megabyte_user_name(cell: RunningCell, tmp_path: Path) -> None:
    client = await _hostile_client(cell, tmp_path, 0, "u" * MEGABYTE, "wrong")
    started = time.monotonic()
    with pytest.raises(UaError) as refused:
        await client.connect()
    assert time.monotonic() - started < 4
    assert "BadUserAccessDenied" in str(refused.value) or "BadIdentityToken" in str(refused.value)
    assert await _a_fresh_mes_connects_browses_and_stores(cell, "AFTER-LOGIN") < 5
    # The operator sees the refusal (in lines that stay short, checked below).
    wait_for(lambda: _gateway_logged(cell, "refused"), 5, what="the refused login in the log")
    _every_log_line_is_bounded_json(cell)


async def test_a_client_certificate_with_a_100_kb_subject(
    cell: RunningCell, tmp_path: Path
) -> None:
    # 100 KB: with 64 KiB chunks the server's transport refuses the OpenSecureChannel, which
    # carries the certificate whole (measured: 64,000 commas pass, 64,500 do not). With larger
    # receive buffers it would pass and be logged like the next one.
    too_big = await _hostile_client(cell, tmp_path, 100_000, "mes", "mes-sim")
    try:
        await too_big.connect()
    except UaError as refused:
        assert "BadRequestTooLarge" in str(refused), refused
    else:
        await too_big.disconnect()
    assert await _a_fresh_mes_connects_browses_and_stores(cell, "AFTER-CERT-100K") < 5

    # The largest that gets through reaches the gateway, which logs its subject (in --sim it
    # trusts it on first use; outside, it refuses it and logs the same subject).
    largest = await _hostile_client(cell, tmp_path, LARGEST_SUBJECT_COMMAS, "mes", "mes-sim")
    await largest.connect()
    await largest.disconnect()
    assert await _a_fresh_mes_connects_browses_and_stores(cell, "AFTER-CERT-62K") < 5
    trusted = wait_for(
        lambda: _gateway_logged(cell, "sim: trusted the client certificate"),
        5,
        what="the certificate in the log",
    )
    # The subject is cut; what follows it in the message is kept.
    assert "(OU=\\,\\," in trusted and "…[cut " in trusted
    assert trusted.endswith(" from 127.0.0.1 on first use")
    _every_log_line_is_bounded_json(cell)
    # The ledger, kept for years, keeps the subject's head and says it was cut.
    entries = wait_for(
        lambda: [e for e in ledger(cell) if e.action == "opcua.cert_trusted_on_first_use"],
        5,
        what="the trust on first use in the ledger",
    )
    subjects = [str(e.parameters["subject"]) for e in entries]
    assert any(s.startswith("OU=\\,\\,") and "…[cut " in s for s in subjects), subjects
    assert all(len(s) < 1_100 for s in subjects)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


def test_then_sigterm_stops_the_whole_cell_within_10_s(cell: RunningCell) -> None:
    info = cell.run_info()
    services = info["services"]
    assert isinstance(services, dict)
    pids = [int(s["pid"]) for s in services.values()] + [int(str(info["mockplc_pid"]))]
    assert all(_alive(pid) for pid in pids)
    started = time.monotonic()
    cell.process.send_signal(signal.SIGTERM)
    cell.process.wait(timeout=10)
    assert time.monotonic() - started < 10
    assert cell.process.returncode == 0  # no service had to be SIGKILLed: none was stuck
    wait_for(lambda: not any(_alive(pid) for pid in pids), 2, what="no process of the cell left")
