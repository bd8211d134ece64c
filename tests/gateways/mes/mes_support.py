"""An asyncua client on a running cell's MES server, the way a plant MES would use it."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import tempfile
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asyncua import Client, Node, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

from tests.conftest import RunningCell

ISA95_URI = "http://opcfoundation.org/UA/ISA95-JOBCONTROL_V2/"
JOBS_URI = "http://opcfoundation.org/UA/Machinery/Jobs/"
MACHINERY_URI = "http://opcfoundation.org/UA/Machinery/"
DI_URI = "http://opcfoundation.org/UA/DI/"
VENDOR_URI = "urn:cell-supervisor:opcua:cell"
STATUS_EVENT_TYPE = 1006  # ISA95JobOrderStatusEventType
RS_OK = 1
RS_UNKNOWN_ID = 1 << 1
RS_INVALID_STATE = 1 << 3
RS_UNABLE_TO_ACCEPT = 1 << 4
RS_INVALID_REQUEST = 1 << 32
RS_NO_ANSWER_IN_TIME = 1 << 33


@dataclass
class Mes:
    """A connected client and the nodes a test needs, found by browse names alone."""

    client: Client
    ns: dict[str, int]
    cell: Node
    control: Node
    results: Node
    events: list[Any] = field(default_factory=list)

    def isa(self, name: str) -> str:
        """A browse name in the ISA-95 Job Control namespace."""
        return f"{self.ns[ISA95_URI]}:{name}"

    async def method(self, owner: Node, name: str) -> Node:
        """A method of JobOrderControl or JobOrderResults by its browse name."""
        node: Node = await owner.get_child(self.isa(name))
        return node

    async def call(self, owner: Node, name: str, *inputs: ua.Variant) -> ua.CallMethodResult:
        """Call through the low-level service, so Uncertain results keep their outputs."""
        request = ua.CallMethodRequest(
            ObjectId=owner.nodeid,
            MethodId=(await self.method(owner, name)).nodeid,
            InputArguments=list(inputs),
        )
        result: ua.CallMethodResult = (await self.client.uaclient.call([request]))[0]
        return result

    async def store(self, order: Any, start: bool = False) -> ua.CallMethodResult:
        """Store (or StoreAndStart) a job order."""
        return await self.call(
            self.control, "StoreAndStart" if start else "Store", ua.Variant(order), comments()
        )

    async def control_call(self, name: str, job_id: str) -> ua.CallMethodResult:
        """Start, Pause, Clear, ... a job order by id."""
        return await self.call(self.control, name, ua.Variant(job_id), comments("from the test"))

    async def job_list(self) -> list[Any]:
        """JobOrderList as it reads now."""
        node = await self.control.get_child(self.isa("JobOrderList"))
        return list(await node.read_value() or [])

    async def response_list(self) -> list[Any]:
        """JobOrderResponseList as it reads now."""
        node = await self.results.get_child(self.isa("JobOrderResponseList"))
        return list(await node.read_value() or [])

    async def state_of(self, job_id: str) -> str | None:
        """A job's top-level state in JobOrderList, or None when it is not listed."""
        for entry in await self.job_list():
            if entry.JobOrder.JobOrderID == job_id:
                return str(entry.State[0].StateText.Text)
        return None


def comments(*texts: str) -> ua.Variant:
    """A Comment argument (LocalizedText[])."""
    return ua.Variant([ua.LocalizedText(t) for t in texts], ua.VariantType.LocalizedText)


def job_order(job_id: str, program: str = "2", runs: Any = 2) -> Any:
    """An ISA95JobOrderDataType for a program with RunsPlanned (UInt32 unless a Variant given)."""
    value = runs if isinstance(runs, ua.Variant) else ua.Variant(runs, ua.VariantType.UInt32)
    return ua.ISA95JobOrderDataType(
        JobOrderID=job_id,
        WorkMasterID=[ua.ISA95WorkMasterDataType(ID=program)],
        JobOrderParameters=[ua.ISA95ParameterDataType(ID="RunsPlanned", Value=value)],
    )


def return_status(result: ua.CallMethodResult) -> int:
    """The ReturnStatus output (the last output argument)."""
    return int(result.OutputArguments[-1].Value)


class _EventHandler:
    def __init__(self, sink: list[Any]) -> None:
        self._sink = sink

    def event_notification(self, event: Any) -> None:
        self._sink.append(event)


CLIENT_URI = "urn:cell-supervisor:tests:mes-client"
_CERT_DIR = Path(tempfile.mkdtemp(prefix="mes-client-pki-"))


async def _client_certificate() -> tuple[Path, Path]:
    """The test MES's application certificate (made once per test process)."""
    cert, key = _CERT_DIR / "client.der", _CERT_DIR / "client.pem"
    await setup_self_signed_certificate(
        key,
        cert,
        CLIENT_URI,
        socket.gethostname(),
        [ExtendedKeyUsageOID.CLIENT_AUTH],
        {"commonName": "cell tests MES client"},
    )
    return cert, key


async def make_client(
    cell: RunningCell,
    user: str | None = "mes",
    password: str = "mes-sim",
    timeout_s: float = 4,
    watchdog_s: float = 1.0,
) -> Client:
    """A client as a plant MES connects: Basic256Sha256 SignAndEncrypt with its certificate
    (trusted on first use in --sim) and a user name; `user=None` is anonymous over NoSecurity."""
    client = Client(
        f"opc.tcp://127.0.0.1:{cell.settings.opcua_port}/",
        timeout=timeout_s,
        watchdog_intervall=watchdog_s,
    )
    if user is not None:
        client.application_uri = CLIENT_URI
        cert, key = await _client_certificate()
        await client.set_security(
            SecurityPolicyBasic256Sha256,
            str(cert),
            str(key),
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )
        client.set_user(user)
        client.set_password(password)
    return client


@contextlib.asynccontextmanager
async def connect(
    cell: RunningCell,
    events: bool = False,
    user: str | None = "mes",
    password: str = "mes-sim",
    timeout_s: float = 4,
    watchdog_s: float = 1.0,
) -> AsyncIterator[Mes]:
    """Connect, find the nodes by browse names, optionally subscribe to the status events
    (`timeout_s` the request timeout, `watchdog_s` asyncua's connection probe: its defaults)."""
    client = await make_client(cell, user, password, timeout_s, watchdog_s)
    await client.connect()
    try:
        await client.load_data_type_definitions()
        uris = await client.get_namespace_array()
        ns = {uri: uris.index(uri) for uri in (ISA95_URI, JOBS_URI, MACHINERY_URI, DI_URI)}
        ns[VENDOR_URI] = uris.index(VENDOR_URI)
        machinery, jobs = ns[MACHINERY_URI], ns[JOBS_URI]
        cell_node = await client.nodes.objects.get_child(
            [f"{machinery}:Machines", f"{ns[VENDOR_URI]}:{cell.settings.cell_name}"]
        )
        management = await cell_node.get_child(
            [f"{machinery}:MachineryBuildingBlocks", f"{jobs}:JobManagement"]
        )
        mes = Mes(
            client=client,
            ns=ns,
            cell=cell_node,
            control=await management.get_child(f"{jobs}:JobOrderControl"),
            results=await management.get_child(f"{jobs}:JobOrderResults"),
        )
        if events:
            subscription = await client.create_subscription(50, _EventHandler(mes.events))
            await subscription.subscribe_events(
                client.nodes.server, ua.NodeId(STATUS_EVENT_TYPE, ns[ISA95_URI])
            )
        yield mes
    finally:
        with contextlib.suppress(Exception):
            await client.disconnect()


async def eventually(probe: Any, timeout_s: float, what: str, interval_s: float = 0.1) -> Any:
    """Await `probe()` until it returns something truthy; fail after the timeout."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = await probe()
        if last:
            return last
        await asyncio.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last: {last!r}")
