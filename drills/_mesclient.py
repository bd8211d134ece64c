"""The runner's MES: an OPC UA client on the cell's MES endpoint as the sim's `mes` account,
making JobOrderControl calls and watching the job status events on the Server object."""

from __future__ import annotations

import contextlib
import logging
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

from asyncua import Client, Node, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

from drills._model import JobSpec
from drills._observe import Recorder
from drills._results import Lane

log = logging.getLogger(__name__)

ISA95_URI = "http://opcfoundation.org/UA/ISA95-JOBCONTROL_V2/"
JOBS_URI = "http://opcfoundation.org/UA/Machinery/Jobs/"
MACHINERY_URI = "http://opcfoundation.org/UA/Machinery/"
STATUS_EVENT_TYPE = 1006  # ISA95JobOrderStatusEventType in the ISA-95 Job Control namespace
CLIENT_URI = "urn:cell-supervisor:drills:mes-client"
RS_OK = 1  # ReturnStatus bit 0: the call was accepted


class MesError(Exception):
    """The MES endpoint could not be reached, or a call was not accepted."""


class _Events:
    def __init__(self, client: MesClient) -> None:
        self._client = client

    def event_notification(self, event: Any) -> None:
        self._client.on_event(event)

    def status_change_notification(self, status: Any) -> None:
        # The subscription's own end (the server gone, say): the link's loss is the news.
        self._client.on_status_change(status)


class MesClient:
    """One OPC UA session as `mes` (Basic256Sha256 SignAndEncrypt, a certificate of its own)."""

    def __init__(
        self, endpoint: str, pki_dir: Path, recorder: Recorder, job_id: Callable[[str], str]
    ) -> None:
        self._endpoint = endpoint.rstrip("/") + "/"
        self._pki_dir = pki_dir
        self._recorder = recorder
        # Maps a drill-local job id to the one the cell knows; set per drill by the runner.
        self.job_id: Callable[[str], str] = job_id
        self._client: Client | None = None
        self._control: Node | None = None
        self._isa = 0

    @property
    def connected(self) -> bool:
        """Whether a session is open."""
        return self._client is not None

    async def connect(self) -> None:
        """Open the session, find JobOrderControl by browse names, subscribe to the events."""
        if self._client is not None:
            return
        cert, key = await self._certificate()
        client = Client(self._endpoint, timeout=4, watchdog_intervall=2.0)
        client.application_uri = CLIENT_URI
        await client.set_security(
            SecurityPolicyBasic256Sha256,
            str(cert),
            str(key),
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )
        client.set_user("mes")
        client.set_password("mes-sim")
        try:
            await client.connect()
            await client.load_data_type_definitions()
            uris = await client.get_namespace_array()
            machinery, jobs = uris.index(MACHINERY_URI), uris.index(JOBS_URI)
            machines = await client.nodes.objects.get_child(f"{machinery}:Machines")
            cells = await machines.get_children()
            if not cells:
                raise MesError("no cell under Objects/Machines")
            management = await cells[0].get_child(
                [f"{machinery}:MachineryBuildingBlocks", f"{jobs}:JobManagement"]
            )
            self._control = await management.get_child(f"{jobs}:JobOrderControl")
            self._isa = uris.index(ISA95_URI)
            subscription = await client.create_subscription(20, _Events(self))
            await subscription.subscribe_events(
                client.nodes.server, ua.NodeId(STATUS_EVENT_TYPE, self._isa)
            )
        except Exception as err:
            with contextlib.suppress(Exception):
                await client.disconnect()
            raise MesError(f"OPC UA {self._endpoint} as mes: {err!r}") from err
        self._client = client
        self._recorder.note(Lane.OPCUA, "MES connected", {"endpoint": self._endpoint})

    async def _certificate(self) -> tuple[Path, Path]:
        cert, key = self._pki_dir / "mes-client.der", self._pki_dir / "mes-client.pem"
        if not cert.exists():
            self._pki_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
            await setup_self_signed_certificate(
                key,
                cert,
                CLIENT_URI,
                socket.gethostname(),
                [ExtendedKeyUsageOID.CLIENT_AUTH],
                {"commonName": "cell drills MES client"},
            )
        return cert, key

    async def disconnect(self, abrupt: bool = False) -> None:
        """Close the session; `abrupt` drops the connection without closing the session."""
        client, self._client = self._client, None
        if client is None:
            return
        if abrupt:
            # As a crashed MES would: the socket goes, the session is left to time out.
            with contextlib.suppress(Exception):
                client.uaclient.protocol.transport.close()
            # On a closed connection this sends nothing (the server keeps the session until
            # it times out) but ends the client's publish loop, which would retry for ever.
            with contextlib.suppress(Exception):
                await client.disconnect()
        else:
            with contextlib.suppress(Exception):
                await client.disconnect()
        self._recorder.note(Lane.OPCUA, "MES disconnected", {"abrupt": abrupt})

    def on_status_change(self, status: Any) -> None:
        """The subscription's status changed (it ended): on the timeline."""
        self._recorder.note(Lane.OPCUA, "MES subscription ended", {"status": str(status)})

    def on_event(self, event: Any) -> None:
        """A job status event: its job and top-level state, as an `opcua` entry."""
        try:
            job_id = str(event.JobOrder.JobOrderID) if event.JobOrder is not None else ""
            state = str(event.JobState[0].StateText.Text) if event.JobState else ""
            message = str(getattr(event.Message, "Text", "") or "")
        except (AttributeError, IndexError, TypeError):
            return
        entry = {"job": job_id, "state": state, "message": message}
        self._recorder.entry("opcua", entry)
        self._recorder.note(Lane.OPCUA, f"{job_id} {state}", entry)

    async def call(self, name: str, job: JobSpec | None) -> str:
        """A JobOrderControl method; returns a sentence, MesError unless ReturnStatus is OK."""
        if name == "Disconnect":
            await self.disconnect(abrupt=True)
            return "disconnected"
        await self.connect()
        if name == "Connect":
            return "connected"
        if job is None:
            raise MesError(f"{name} needs a job")
        assert self._client is not None and self._control is not None
        job_id = self.job_id(job.id)
        comment = ua.Variant([ua.LocalizedText("drill")], ua.VariantType.LocalizedText)
        if name in ("Store", "StoreAndStart"):
            order = ua.ISA95JobOrderDataType(
                JobOrderID=job_id,
                WorkMasterID=[ua.ISA95WorkMasterDataType(ID=str(job.program))],
                Priority=job.priority,
                JobOrderParameters=[
                    ua.ISA95ParameterDataType(
                        ID="RunsPlanned", Value=ua.Variant(job.runs, ua.VariantType.UInt32)
                    )
                ],
            )
            inputs = [ua.Variant(order), comment]
        else:
            inputs = [ua.Variant(job_id), comment]
        method = await self._control.get_child(f"{self._isa}:{name}")
        request = ua.CallMethodRequest(
            ObjectId=self._control.nodeid, MethodId=method.nodeid, InputArguments=inputs
        )
        try:
            result = (await self._client.uaclient.call([request]))[0]
        except Exception as err:
            raise MesError(f"{name} {job_id}: {err!r}") from err
        status = int(result.OutputArguments[-1].Value) if result.OutputArguments else 0
        if not result.StatusCode.is_good() or not status & RS_OK:
            raise MesError(f"{name} {job_id}: {result.StatusCode.name}, ReturnStatus 0x{status:x}")
        return f"{name} {job_id}: accepted"
