"""Slots per client: silent sockets, a greedy viewer and anonymous clients cannot keep the MES out.

Against a real `cell run --sim`: raw TCP sockets that never send Hello are closed by the server
within about 2 s and never take a session's room; a viewer (its own certificate) holding every
session and subscription it may is refused past its caps, and so is an anonymous client on the
NoSecurity endpoint past its 2 subscriptions, while the MES (the `mes` account, its own
certificate) still connects, subscribes to events and stores a job. The caps' arithmetic (the
room reserved for `mes`) and the once-a-minute refusal log are checked on their own, on a fake
clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time
import uuid
from collections.abc import AsyncIterator, Awaitable
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.ua.ua_binary import uatcp_to_binary
from asyncua.ua.uaerrors import UaStatusCodeError
from cryptography.x509.oid import ExtendedKeyUsageOID

from cell import FakeClock
from gateways.mes._slots import Holder, SlotCaps, Slots, _RefusalLog, refusal
from tests.cell_flow import ledger
from tests.conftest import RunningCell
from tests.gateways.mes.mes_support import (
    connect,
    eventually,
    job_order,
    make_client,
    return_status,
)

pytestmark = pytest.mark.timeout(180)

CAPS = SlotCaps()
SILENT_SOCKETS = 60
REJECTED_SESSIONS = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_RejectedSessionCount
)
REJECTED_REQUESTS = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_RejectedRequestsCount
)


# -- the caps' arithmetic, on its own ---------------------------------------------------------

VIEWER = Holder("viewer", mes=False, anonymous=False, certificate=b"viewer-cert")
MES = Holder("mes", mes=True, anonymous=False, certificate=b"mes-cert")
ANONYMOUS = Holder("anonymous", mes=False, anonymous=True)


def _subscription_refusal(holder: Holder, held: list[Holder]) -> str | None:
    return refusal(
        holder,
        held,
        total_max=CAPS.subscriptions_max,
        reserved_for_mes=CAPS.subscriptions_reserved_for_mes,
        per_client=CAPS.subscriptions_per_client,
        anonymous_max=CAPS.anonymous_subscriptions_max,
    )


def test_the_room_reserved_for_mes_is_left_to_mes_whoever_else_fills_the_rest() -> None:
    # Non-mes clients, each within its own caps, fill everything not reserved.
    others = [
        Holder(f"viewer{i}", mes=False, anonymous=False, certificate=f"cert{i}".encode())
        for i in range(CAPS.subscriptions_max - CAPS.subscriptions_reserved_for_mes)
    ]
    assert _subscription_refusal(VIEWER, others) == "the 48 not reserved for role mes are taken"
    assert _subscription_refusal(MES, others) is None
    # mes takes its reserved room and may go on into the shared room if it is free.
    with_mes = others + [MES] * CAPS.subscriptions_reserved_for_mes
    assert _subscription_refusal(MES, with_mes) == "the server's 64 are all taken"


def test_one_user_or_one_certificate_holds_no_more_than_its_cap() -> None:
    held = [VIEWER] * CAPS.subscriptions_per_client
    assert _subscription_refusal(VIEWER, held) == "user 'viewer' holds 16 already"
    # The same user on another certificate: the user's cap still holds.
    other_cert = Holder("viewer", mes=False, anonymous=False, certificate=b"other")
    assert _subscription_refusal(other_cert, held) == "user 'viewer' holds 16 already"
    # Another user on the same certificate: the certificate's cap holds.
    same_cert = Holder("viewer2", mes=False, anonymous=False, certificate=b"viewer-cert")
    assert _subscription_refusal(same_cert, held) == "its client certificate holds 16 already"
    assert _subscription_refusal(MES, held) is None


def test_anonymous_sessions_share_two_subscriptions() -> None:
    assert _subscription_refusal(ANONYMOUS, [ANONYMOUS]) is None
    held = [ANONYMOUS, ANONYMOUS]
    assert _subscription_refusal(ANONYMOUS, held) == "anonymous sessions hold their 2 already"
    assert _subscription_refusal(VIEWER, held) is None


async def test_refusals_are_logged_once_per_client_per_minute_with_counts(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    refusals = _RefusalLog(clock)
    caplog.set_level(logging.WARNING, logger="gateways.mes._slots")
    for _ in range(5):
        refusals.note("subscription", "user 'viewer'", "full")
    refusals.note("subscription", "user 'other'", "full")
    await clock.advance(59)
    refusals.note("subscription", "user 'viewer'", "full")
    await clock.advance(1)
    refusals.note("subscription", "user 'viewer'", "full")
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "OPC UA subscription refused for user 'viewer': full "
        "(1 refused in the last minute, 1 in all)",
        "OPC UA subscription refused for user 'other': full "
        "(1 refused in the last minute, 1 in all)",
        "OPC UA subscription refused for user 'viewer': full "
        "(6 refused in the last minute, 7 in all)",
    ]
    assert refusals.counts["subscription"] == 8


class _Transport:
    """What the slots use of an asyncio transport."""

    def __init__(self, protocol: _Protocol, address: str) -> None:
        self._protocol = protocol
        self._address = address
        self.closed = False

    def get_protocol(self) -> _Protocol:
        return self._protocol

    def get_extra_info(self, name: str) -> object:
        return (self._address, 40000) if name == "peername" else None

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True


class _Processor:
    session = None

    async def process(self, header: object, body: object) -> bool:
        return True


class _Protocol:
    """What the slots use of asyncua's OPCUAProtocol: its processor and the server's list."""

    def __init__(self, clients: list[_Protocol], address: str) -> None:
        self.processor = _Processor()
        self.clients = clients
        self.transport = _Transport(self, address)


class _Header:
    def __init__(self, kind: str) -> None:
        self.MessageType = kind


def _connect(slots: Slots, clients: list[_Protocol], address: str) -> _Protocol:
    protocol = _Protocol(clients, address)
    slots.admit(protocol.transport)  # as asyncua does: before the protocol joins `clients`
    clients.append(protocol)
    return protocol


async def _hello(protocol: _Protocol) -> bool:
    return bool(await protocol.processor.process(_Header(ua.MessageType.Hello), b""))


async def test_the_hello_limit_and_the_pools_on_the_injected_clock() -> None:
    clock = FakeClock()
    caps = SlotCaps(silent_max=3, opening_max=3, opening_per_address=2)
    slots = Slots(None, caps, clock)
    clients: list[_Protocol] = []
    talking = _connect(slots, clients, "10.0.0.1")
    assert await _hello(talking)
    silent = [_connect(slots, clients, "10.0.0.2") for _ in range(3)]
    # A fourth silent one takes the place of the oldest.
    newest = _connect(slots, clients, "10.0.0.2")
    assert [p.transport.closed for p in silent] == [True, False, False]
    await asyncio.sleep(0)  # the Hello watches start
    # Two seconds on, the silent ones are closed; the one that said Hello is not.
    await clock.advance(1.9)
    assert not newest.transport.closed
    await clock.advance(0.2)
    assert all(p.transport.closed for p in [*silent, newest])
    assert not talking.transport.closed
    # Per address, then in all, the connections that said Hello and opened no session.
    second = _connect(slots, clients, "10.0.0.1")
    assert await _hello(second)
    third = _connect(slots, clients, "10.0.0.1")
    assert not await _hello(third)  # the third from 10.0.0.1: asyncua closes it
    elsewhere = _connect(slots, clients, "10.0.0.3")
    assert await _hello(elsewhere)
    full = _connect(slots, clients, "10.0.0.4")
    assert not await _hello(full)
    # One taken place, three past the Hello limit, two refused at their Hello.
    assert slots.statistics() == {"connection": 6}


async def test_the_slots_keep_no_closed_connection_alive() -> None:
    clock = FakeClock()
    slots = Slots(None, SlotCaps(), clock)
    clients: list[_Protocol] = []
    protocol = _connect(slots, clients, "10.0.0.1")
    assert await _hello(protocol)
    await asyncio.sleep(0)  # the Hello watch starts...
    await clock.advance(SlotCaps().hello_timeout_s)  # ...and ends
    clients.clear()
    del protocol
    gc.collect()
    assert len(slots._openings) == 0


# -- against a running cell -------------------------------------------------------------------


async def _own_client(cell: RunningCell, folder: Path, user: str, password: str) -> Client:
    """A client with a certificate of its own (not the test MES's), trusted on first use."""
    uri = f"urn:cell-tests:slots:{folder.name}"
    cert, key = folder / "client.der", folder / "client.pem"
    if not await asyncio.to_thread(cert.exists):
        await asyncio.to_thread(folder.mkdir, parents=True, exist_ok=True)
        await setup_self_signed_certificate(
            key, cert, uri, "127.0.0.1", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": uri}
        )
    client = Client(f"opc.tcp://127.0.0.1:{cell.settings.opcua_port}/", timeout=4)
    client.application_uri = uri
    await client.set_security(
        SecurityPolicyBasic256Sha256,
        str(cert),
        str(key),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )
    client.set_user(user)
    client.set_password(password)
    return client


async def _code_of(call: Awaitable[object]) -> int:
    """The status a refused service call raised (fails when it was not refused)."""
    with pytest.raises(UaStatusCodeError) as refused:
        await call
    return int(refused.value.code)


class _SilentSockets:
    """`count` TCP connections that never send a byte, each reopened as soon as the server
    closes it (an attacker keeping the slots busy), and how often that happened."""

    def __init__(self, port: int, count: int) -> None:
        self._port = port
        self._count = count
        self.closed_by_server = 0
        self._tasks: list[asyncio.Task[None]] = []

    async def _hold(self) -> None:
        while True:
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", self._port)
            except OSError:
                await asyncio.sleep(0.2)
                continue
            try:
                if await reader.read(1) == b"":
                    self.closed_by_server += 1
            except OSError:
                self.closed_by_server += 1
            finally:
                writer.close()
            await asyncio.sleep(0.2)

    async def __aenter__(self) -> _SilentSockets:
        self._tasks = [asyncio.create_task(self._hold()) for _ in range(self._count)]
        await asyncio.sleep(0.5)  # all of them connected
        return self

    async def __aexit__(self, *exc: object) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


@contextlib.asynccontextmanager
async def _clients() -> AsyncIterator[list[Client]]:
    held: list[Client] = []
    try:
        yield held
    finally:
        for client in held:
            with contextlib.suppress(Exception):
                await client.disconnect()


async def test_silent_sockets_a_greedy_viewer_and_anonymous_clients_leave_room_for_the_mes(
    shared_cell: RunningCell, tmp_path: Path
) -> None:
    cell = shared_cell
    async with (
        _SilentSockets(cell.settings.opcua_port, SILENT_SOCKETS) as silent,
        _clients() as held,
    ):
        # A viewer with a certificate of its own takes every session it may...
        viewer_cert = tmp_path / "viewer"
        for _ in range(CAPS.sessions_per_client):
            client = await _own_client(cell, viewer_cert, "viewer", "viewer-sim")
            await client.connect()
            held.append(client)
        one_more = await _own_client(cell, viewer_cert, "viewer", "viewer-sim")
        assert await _code_of(one_more.connect()) == ua.StatusCodes.BadTooManySessions
        with contextlib.suppress(Exception):
            await one_more.disconnect()
        # ...and every subscription.
        viewer = held[0]
        for _ in range(CAPS.subscriptions_per_client):
            await viewer.create_subscription(1000, None)
        for _ in range(2):
            code = await _code_of(viewer.create_subscription(1000, None))
            assert code == ua.StatusCodes.BadTooManySubscriptions
        # Anonymous clients on the NoSecurity endpoint take what they may (2 together).
        for _ in range(2):
            anonymous = await make_client(cell, user=None)
            await anonymous.connect()
            held.append(anonymous)
        first, second = held[-2:]
        await first.create_subscription(1000, None)
        await second.create_subscription(1000, None)
        code = await _code_of(first.create_subscription(1000, None))
        assert code == ua.StatusCodes.BadTooManySubscriptions

        # The MES, with its own certificate, connects, subscribes to events and stores a job.
        started = time.monotonic()
        job_id = f"SLOTS-{uuid.uuid4().hex[:8]}"
        async with connect(cell, events=True) as mes:
            result = await mes.store(job_order(job_id))
            assert result.StatusCode.is_good(), result
            assert return_status(result) == 1
            await eventually(
                lambda: _stored(mes.events, job_id), 10, f"the status event of {job_id}"
            )
            assert await mes.state_of(job_id) is not None
            mes_took_s = time.monotonic() - started
            # What the refusals left in the standard diagnostics, as any client reads them.
            rejected = await eventually(
                lambda: _rejected(mes.client), 5, "the refusals in ServerDiagnosticsSummary"
            )
            assert rejected[0] >= 1 and rejected[1] >= 3, rejected
        assert silent.closed_by_server > 0  # the silent sockets were being shut all along
    print(
        f"MES connected, subscribed and stored in {mes_took_s:.2f} s beside "
        f"{SILENT_SOCKETS} silent sockets (closed by the server {silent.closed_by_server} "
        f"times), {CAPS.sessions_per_client} viewer sessions with "
        f"{CAPS.subscriptions_per_client} subscriptions and 2 anonymous ones"
    )
    log = cell.log_path.read_text()
    assert "OPC UA caps: connections before Hello 128 (Hello within 2 s)" in log
    # Two refused subscriptions of the viewer: one log line for that client in this minute.
    viewer_lines = [
        line
        for line in log.splitlines()
        if "OPC UA subscription refused for" in line and "user 'viewer'" in line
    ]
    assert len(viewer_lines) == 1, viewer_lines
    # The viewer's session past its cap had the right password: not a refused login, and
    # nothing in the ledger a holder of valid credentials could fill by retrying.
    refused_logins = [
        e for e in ledger(cell) if e.action == "opcua.login_refused" and e.person == "viewer"
    ]
    assert not refused_logins, refused_logins


async def test_more_silent_sockets_than_their_pool_holds_still_leave_the_mes_in(
    shared_cell: RunningCell,
) -> None:
    # Past the pool of connections before Hello, each new one takes the oldest silent one's
    # place; the MES says Hello at once, so it is never the one let go.
    count = CAPS.silent_max + 40
    async with _SilentSockets(shared_cell.settings.opcua_port, count) as silent:
        started = time.monotonic()
        async with connect(shared_cell) as mes:
            result = await mes.store(job_order(f"SLOTS-{uuid.uuid4().hex[:8]}"))
            assert return_status(result) == 1, result
        took_s = time.monotonic() - started
        assert silent.closed_by_server >= count - CAPS.silent_max
    print(f"MES connected and stored in {took_s:.2f} s beside {count} silent sockets")


async def _stored(events: list[object], job_id: str) -> bool:
    return any(getattr(getattr(e, "JobOrder", None), "JobOrderID", None) == job_id for e in events)


async def _rejected(client: Client) -> tuple[int, int] | None:
    sessions = int(await client.get_node(REJECTED_SESSIONS).read_value())
    requests = int(await client.get_node(REJECTED_REQUESTS).read_value())
    return (sessions, requests) if sessions and requests else None


async def test_a_silent_socket_is_closed_within_about_two_seconds_and_a_talking_one_is_not(
    shared_cell: RunningCell,
) -> None:
    port = shared_cell.settings.opcua_port
    silent_reader, silent_writer = await asyncio.open_connection("127.0.0.1", port)
    talking_reader, talking_writer = await asyncio.open_connection("127.0.0.1", port)
    hello = ua.Hello()
    hello.EndpointUrl = f"opc.tcp://127.0.0.1:{port}/"
    talking_writer.write(uatcp_to_binary(ua.MessageType.Hello, hello))
    started = time.monotonic()
    try:
        # The server answers the Hello (an Acknowledge), and says nothing to the silent one.
        header = await asyncio.wait_for(talking_reader.readexactly(8), 5)
        assert header[:3] == b"ACK"
        await talking_reader.readexactly(int.from_bytes(header[4:8], "little") - 8)
        # The FIN comes from the server: asyncua alone would wait 10 s (activation watchdog).
        assert await asyncio.wait_for(silent_reader.read(1), 6) == b""
        silent_s = time.monotonic() - started
        # The one that said Hello is still open after the silent one was closed.
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(talking_reader.read(1), 1.5)
    finally:
        silent_writer.close()
        talking_writer.close()
    print(f"a silent socket closed by the server after {silent_s:.2f} s")
    assert silent_s >= 1.0, "closed before the Hello limit"


async def test_connections_that_said_hello_and_stall_are_capped_per_address(
    shared_cell: RunningCell,
) -> None:
    port = shared_cell.settings.opcua_port
    hello = ua.Hello()
    hello.EndpointUrl = f"opc.tcp://127.0.0.1:{port}/"
    stalled: list[asyncio.StreamWriter] = []
    try:
        for _ in range(CAPS.opening_per_address):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(uatcp_to_binary(ua.MessageType.Hello, hello))
            stalled.append(writer)
            assert (await asyncio.wait_for(reader.readexactly(3), 5)) == b"ACK"
        # One more from the same address is closed at its Hello, unanswered.
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        stalled.append(writer)
        writer.write(uatcp_to_binary(ua.MessageType.Hello, hello))
        assert await asyncio.wait_for(reader.read(3), 5) == b""
    finally:
        for writer in stalled:
            writer.close()
    await asyncio.sleep(1.0)  # the server has seen the FINs
    # Once they are gone, a client from that address gets in again.
    async with connect(shared_cell) as mes:
        assert await mes.job_list() is not None


async def test_the_none_endpoint_offers_two_subscriptions_in_all(shared_cell: RunningCell) -> None:
    async with _clients() as held:
        for _ in range(2):
            client = await make_client(shared_cell, user=None)
            await client.connect()
            held.append(client)
        first, second = held
        subscription = await first.create_subscription(100, None)
        await subscription.subscribe_events(first.nodes.server)
        await second.create_subscription(100, None)
        for client in held:
            code = await _code_of(client.create_subscription(100, None))
            assert code == ua.StatusCodes.BadTooManySubscriptions
        # Once one is given back, the next anonymous client may have it.
        await subscription.delete()
        third = await make_client(shared_cell, user=None)
        await third.connect()
        held.append(third)
        events = await third.create_subscription(100, None)
        await events.subscribe_events(third.nodes.server)
