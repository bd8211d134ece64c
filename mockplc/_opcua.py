"""The register image as OPC UA variables: an asyncua server over the same memory as Modbus.

The address space is a view of the one register image (`ModbusFace`), refreshed after every
scan, every injection and every write; it is never a second copy that could drift. Writes are
taken out of asyncua's attribute service and handed to the same write hook as Modbus writes,
so the map's write rules, the handshake and the interlocks behave identically on both faces.

This is a simulator endpoint on internal loopback only (the public port is the fault proxy in
front of it): NoSecurity and anonymous by default, or, with a `MockOpcUaSecurity`, Basic256Sha256
SignAndEncrypt only with its own certificate and trusted client certificates (`_opcua_security`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asyncua import Server, ua
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.server.address_space import AttributeService

from mockplc._opcua_security import MockOpcUaSecurity, secure_server
from mockplc._registers import REGISTER_MAP, STATUS_BLOCK_END, RegisterPoint
from mockplc._server import ModbusFace

_log = logging.getLogger("mockplc.opcua")

NAMESPACE_URI = "urn:cell-supervisor:mockplc"
OBJECT_NAME = "MockPLC"
STATUS_ARRAY = "Status"
# Abandoned sessions (a gateway cut off by drop-link) are reaped after this long.
_MAX_SESSION_TIMEOUT_MS = 10_000


@dataclass(frozen=True, slots=True)
class OpcUaVariable:
    """One variable of the mock's address space and the registers it shows."""

    name: str
    first_register: int
    words: int
    variant: ua.VariantType
    writable: bool
    doc: str

    @property
    def registers(self) -> range:
        """The register addresses the variable is made of."""
        return range(self.first_register, self.first_register + self.words)

    def value(self, image: Sequence[int]) -> int | list[int]:
        """The variable's value in a full register image (u32 high word first)."""
        if self.name == STATUS_ARRAY:
            return list(image[: self.words])
        value = 0
        for address in self.registers:
            value = (value << 16) | image[address]
        return value

    @property
    def type_name(self) -> str:
        """The OPC UA data type as an integrator reads it."""
        return "UInt16[40]" if self.name == STATUS_ARRAY else self.variant.name


def _variable(point: RegisterPoint) -> OpcUaVariable:
    variant = ua.VariantType.UInt32 if point.words == 2 else ua.VariantType.UInt16
    return OpcUaVariable(point.name, point.address, point.words, variant, point.writable, point.doc)


OPCUA_VARIABLES: tuple[OpcUaVariable, ...] = (
    OpcUaVariable(
        STATUS_ARRAY,
        0,
        STATUS_BLOCK_END,
        ua.VariantType.UInt16,
        False,
        "registers 0..39 as one array, updated whole once per scan: one read or one monitored "
        "item gives a consistent status image, as one Modbus FC3 read does",
    ),
    *(_variable(point) for point in REGISTER_MAP),
)


# asyncua's own default for a write made by the server itself.
_ADMIN = User(role=UserRole.Admin)


class _AnonymousUsers:
    """Anonymous sessions as plain users (never admin); no user names are accepted."""

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        return User(role=UserRole.User) if username is None else None


class _RegisterWrites(AttributeService):  # type: ignore[misc]  # asyncua ships untyped
    """asyncua's attribute service with register writes routed through the shared write hook."""

    def __init__(self, server: Server, face: OpcUaFace) -> None:
        super().__init__(server.iserver.aspace)
        self._face = face

    async def write(
        self, params: ua.WriteParameters, user: User | None = None
    ) -> list[ua.StatusCode]:
        if not any(self._face.variable_of(w.NodeId) for w in params.NodesToWrite):
            # Everything else keeps asyncua's rules (anonymous users may write nothing).
            others: list[ua.StatusCode] = await super().write(params, user or _ADMIN)
            return others
        return await self._face.write_request(params.NodesToWrite)


def _status(code: int) -> ua.StatusCode:
    return ua.StatusCode(code)


class OpcUaFace:
    """The register image served as OPC UA variables under Objects/MockPLC."""

    def __init__(self, memory: ModbusFace, security: MockOpcUaSecurity | None = None) -> None:
        self._memory = memory
        self._security = security
        self._server: Server | None = None
        self._namespace = 0
        self._nodes: dict[str, ua.NodeId] = {}
        self._by_node: dict[ua.NodeId, OpcUaVariable] = {}
        self._shown: dict[str, int | list[int]] = {}
        self._port = 0
        self.writes_served = 0

    @property
    def certificate_path(self) -> Path | None:
        """The secured endpoint's certificate file, for a client to trust; None without."""
        return None if self._security is None else self._security.certificate_path

    @property
    def port(self) -> int:
        """The internal port the asyncua server is bound to."""
        return self._port

    def variable_of(self, node_id: ua.NodeId) -> OpcUaVariable | None:
        """The register variable behind a node id, if it is one."""
        return self._by_node.get(node_id)

    async def start(self, host: str) -> None:
        """Build the address space and listen on `host` at a free port."""
        server = Server(user_manager=_AnonymousUsers())
        await server.init()
        server.iserver.max_session_timeout_ms = _MAX_SESSION_TIMEOUT_MS
        server.set_endpoint(f"opc.tcp://{host}:0/")
        if self._security is None:
            server.set_server_name("Mock cell PLC (simulator, NoSecurity)")
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
            server.set_identity_tokens([ua.AnonymousIdentityToken])
        else:
            server.set_server_name("Mock cell PLC (simulator, Basic256Sha256 SignAndEncrypt)")
            await secure_server(server, self._security, host)
        self._namespace = await server.register_namespace(NAMESPACE_URI)
        ns = self._namespace
        plc = await server.nodes.objects.add_object(
            ua.NodeId(OBJECT_NAME, ns), ua.QualifiedName(OBJECT_NAME, ns)
        )
        image = self._memory.snapshot()
        for variable in OPCUA_VARIABLES:
            node_id = ua.NodeId(variable.name, ns)
            value = variable.value(image)
            node = await plc.add_variable(
                node_id, ua.QualifiedName(variable.name, ns), ua.Variant(value, variable.variant)
            )
            await node.write_attribute(
                ua.AttributeIds.Description, ua.DataValue(ua.LocalizedText(variable.doc))
            )
            if variable.writable:
                await node.set_writable()
            self._nodes[variable.name] = node_id
            self._by_node[node_id] = variable
            self._shown[variable.name] = value
        server.iserver.attribute_service = _RegisterWrites(server, self)
        await server.start()
        assert server.bserver is not None  # start() made it
        self._port = int(server.bserver.port)
        self._server = server

    async def aclose(self) -> None:
        """Stop serving; safe to call twice."""
        server, self._server = self._server, None
        if server is not None:
            await server.stop()

    async def refresh(self) -> None:
        """Show the register image as it is now; only changed variables are written."""
        server = self._server
        if server is None:
            return
        image = self._memory.snapshot()
        for variable in OPCUA_VARIABLES:
            value = variable.value(image)
            if value == self._shown[variable.name]:
                continue
            self._shown[variable.name] = value
            await server.write_attribute_value(
                self._nodes[variable.name],
                ua.DataValue(ua.Variant(value, variable.variant)),
            )

    async def write_request(self, requested: Sequence[ua.WriteValue]) -> list[ua.StatusCode]:
        """One OPC UA Write that touches registers: applied whole or refused whole."""
        statuses: list[int] = []
        writes: list[tuple[int, int]] = []
        for item in requested:
            variable = self._by_node.get(item.NodeId)
            variant = item.Value.Value if item.Value is not None else None
            if (
                variable is None
                or item.AttributeId != ua.AttributeIds.Value
                or not variable.writable
            ):
                statuses.append(ua.StatusCodes.BadNotWritable)
            elif (
                variant is None
                or variant.VariantType != ua.VariantType.UInt16
                or not isinstance(variant.Value, int)
                or item.IndexRange
            ):
                statuses.append(ua.StatusCodes.BadTypeMismatch)
            else:
                statuses.append(ua.StatusCodes.Good)
                writes.append((variable.first_register, int(variant.Value)))
        if any(code != ua.StatusCodes.Good for code in statuses):
            # Nothing of a refused request lands, as with a Modbus exception response.
            self._memory.writes_refused += 1
            return [
                _status(ua.StatusCodes.BadNothingToDo if code == ua.StatusCodes.Good else code)
                for code in statuses
            ]
        if not self._memory.write_registers(writes):
            return [_status(ua.StatusCodes.BadNotWritable) for _ in requested]
        self.writes_served += 1
        await self.refresh()
        return [_status(ua.StatusCodes.Good) for _ in requested]
