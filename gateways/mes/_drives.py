"""The drives as Machinery components of the machine, written from the mirrored drive board.

OPC 40001-1 §11 (Machinery 1.04 "Find components of machines"): the machine's identifiable
parts are objects in its `Components` folder (MachineComponentsType), each with an AddIn
`Identification` (MachineryComponentIdentificationType). Every configured drive is one:

    Machines/<CellName>
     └─ HasComponent Components                     MachineComponentsType (Machinery)
         └─ HasComponent <drive name>               Cell:CanOpenDriveType (a DI ComponentType)
             ├─ HasAddIn Identification              MachineryComponentIdentificationType
             └─ NodeId, NmtState, Cia402State, Statusword, Present, HeartbeatAgeMs,
                HeartbeatFresh, HeartbeatLost, LastEmcyCode, LastEmcyText, LastEmcyTime,
                LastEmcyActive, Healthy           (Cell namespace, read-only)

The variables are read-only for every user and have no method. They are written on every change
of the board and the heartbeat age at least every `DRIVE_REFRESH_S`, only what changed (so a
subscription sees one data change per change). Their status follows the board: Good while the
CANopen gateway stands behind it, BadCommunicationError while the gateway reports its CAN bus
down, BadNoCommunication while nothing current comes from the gateway (the mirror's lost board);
NodeId (configuration) and Healthy (the supervisor's own judgement, false when unknown) stay
Good.
"""

from __future__ import annotations

import asyncio
import datetime as dt
from dataclasses import dataclass

from asyncua import Node, Server, ua
from asyncua.common.instantiate_util import instantiate

from cell import Clock, DriveBoard, DriveSnapshot, Feed, Settings, drive_nodes
from cell._drivetypes import NEVER_HEARD_MS
from gateways.mes._addressspace import Namespaces, _add_in, _instantiate

# The heartbeat age is written at least this often when nothing else changes.
DRIVE_REFRESH_S = 1.0

_COMPONENTS_TYPE = 1006  # Machinery: MachineComponentsType
_COMPONENT_IDENTIFICATION_TYPE = 1005  # Machinery: MachineryComponentIdentificationType
_DI_COMPONENT_TYPE = 15063  # DI: ComponentType
_NULL_TIME: dt.datetime = ua.get_win_epoch()  # OPC UA's "no time" (1601-01-01)
_UINT32_MAX = 0xFFFF_FFFF

_V = ua.VariantType
# Browse name, variant type, initial value: the variables of one drive, in browse order.
DRIVE_VARIABLES: tuple[tuple[str, ua.VariantType, object], ...] = (
    ("NodeId", _V.Byte, 0),
    ("NmtState", _V.String, "unknown"),
    ("Cia402State", _V.String, "unknown"),
    ("Statusword", _V.UInt16, 0),
    ("Present", _V.Boolean, False),
    ("HeartbeatAgeMs", _V.UInt32, _UINT32_MAX),
    ("HeartbeatFresh", _V.Boolean, False),
    ("HeartbeatLost", _V.Boolean, False),
    ("LastEmcyCode", _V.UInt16, 0),
    ("LastEmcyText", _V.String, ""),
    ("LastEmcyTime", _V.DateTime, _NULL_TIME),
    ("LastEmcyActive", _V.Boolean, False),
    ("Healthy", _V.Boolean, False),
)
# Always Good: the node id is configuration, Healthy is the supervisor's own judgement.
_ALWAYS_GOOD = frozenset({"NodeId", "Healthy"})
_TYPES = {name: kind for name, kind, _ in DRIVE_VARIABLES}


@dataclass(frozen=True, slots=True)
class DriveComponent:
    """One drive's component object and its variables by browse name."""

    name: str
    node_id: int
    component: Node
    variables: dict[str, Node]


async def build_drive_components(
    server: Server, cell: Node, ns: Namespaces, settings: Settings
) -> tuple[DriveComponent, ...]:
    """The `Components` folder of the machine with one component per configured drive."""
    nodes = drive_nodes(settings)
    if not nodes:
        return ()
    idx = ns.vendor
    base = f"{settings.cell_name}.Components"
    components = await _instantiate(
        cell,
        server.get_node(ua.NodeId(_COMPONENTS_TYPE, ns.machinery)),
        ua.QualifiedName("Components", ns.machinery),
        idx,
    )
    drive_type = await server.get_node(ua.NodeId(_DI_COMPONENT_TYPE, ns.di)).add_object_type(
        ua.NodeId("CanOpenDriveType", idx), ua.QualifiedName("CanOpenDriveType", idx)
    )
    identification_type = server.get_node(ua.NodeId(_COMPONENT_IDENTIFICATION_TYPE, ns.machinery))
    made: list[DriveComponent] = []
    for name, node_id in nodes:
        path = f"{base}.{name}"
        # Without ComponentType's optional nameplate properties: Identification holds those.
        made_nodes = await instantiate(
            components,
            drive_type,
            nodeid=ua.NodeId(path, idx),
            bname=ua.QualifiedName(name, idx),
            dname=ua.LocalizedText(name),
            idx=idx,
            instantiate_optional=False,
        )
        component: Node = made_nodes[0]
        await component.write_attribute(
            ua.AttributeIds.Description,
            ua.DataValue(ua.Variant(ua.LocalizedText(f"CiA 402 drive, CANopen node {node_id}"))),
        )
        # The mandatory nameplate (Manufacturer, SerialNumber: not on the drive board, so
        # empty) and the two optional properties this supervisor knows.
        identification = (
            await instantiate(
                component,
                identification_type,
                bname=ua.QualifiedName("Identification", ns.di),
                dname=ua.LocalizedText("Identification"),
                idx=idx,
                instantiate_optional=False,
            )
        )[0]
        await _add_in(component, identification, ua.ObjectIds.HasComponent)
        for prop, value in (
            ("ComponentName", ua.Variant(ua.LocalizedText(name), ua.VariantType.LocalizedText)),
            ("DeviceClass", ua.Variant("CiA 402 drive (CANopen)", ua.VariantType.String)),
        ):
            prop_id = ua.NodeId(f"{path}.Identification.{prop}", idx)
            await identification.add_property(prop_id, ua.QualifiedName(prop, ns.di), value)
        variables: dict[str, Node] = {}
        for var_name, kind, initial in DRIVE_VARIABLES:
            value = node_id if var_name == "NodeId" else initial
            variables[var_name] = await component.add_variable(
                ua.NodeId(f"{path}.{var_name}", idx),
                ua.QualifiedName(var_name, idx),
                ua.Variant(value, kind),
                datatype=ua.NodeId(kind.value),
            )
        made.append(DriveComponent(name, node_id, component, variables))
    return tuple(made)


def board_status(board: DriveBoard, live: bool) -> ua.StatusCode:
    """The status of a drive's state variables on this board."""
    if not live:
        return ua.StatusCode(ua.StatusCodes.BadNoCommunication)
    if not board.bus_up:
        return ua.StatusCode(ua.StatusCodes.BadCommunicationError)
    return ua.StatusCode(ua.StatusCodes.Good)


def drive_values(drive: DriveSnapshot, silent_ms: int) -> dict[str, object]:
    """The variables' values for one drive, `silent_ms` after the gateway last checked it."""
    emcy = drive.last_emcy
    age_ms = drive.heartbeat_age_ms
    if age_ms != NEVER_HEARD_MS:
        age_ms = min(age_ms + silent_ms, _UINT32_MAX)
    return {
        "NodeId": drive.node_id,
        "NmtState": drive.nmt.value,
        "Cia402State": drive.state.value,
        "Statusword": drive.statusword,
        "Present": drive.present,
        "HeartbeatAgeMs": min(age_ms, _UINT32_MAX),
        "HeartbeatFresh": drive.heartbeat_fresh,
        "HeartbeatLost": drive.heartbeat_lost,
        "LastEmcyCode": emcy.code if emcy is not None else 0,
        "LastEmcyText": emcy.text if emcy is not None else "",
        "LastEmcyTime": _time(emcy.at_ns) if emcy is not None else _NULL_TIME,
        "LastEmcyActive": emcy is not None and emcy.active,
        "Healthy": drive.healthy,
    }


def _time(at_ns: int) -> dt.datetime:
    if at_ns <= 0:
        return _NULL_TIME
    return dt.datetime.fromtimestamp(at_ns / 1e9, tz=dt.UTC)


class DriveWriter:
    """Keeps the drive components current from the mirrored board."""

    def __init__(
        self, components: tuple[DriveComponent, ...], clock: Clock, data_age_limit_ms: int
    ) -> None:
        self._components = components
        self._clock = clock
        self._limit_ns = data_age_limit_ms * 1_000_000
        # What each variable shows now: (value, status code); only a change is written.
        self._shown: dict[tuple[str, str], tuple[object, int]] = {}

    def live(self, board: DriveBoard) -> bool:
        """Whether the gateway stood behind `board` within the data-age limit."""
        checked = board.checked_at_mono_ns
        return checked > 0 and self._clock.monotonic_ns() - checked < self._limit_ns

    async def show(self, board: DriveBoard) -> int:
        """Write what changed on this board; returns how many variables were written."""
        now_ns = self._clock.monotonic_ns()
        live = self.live(board)
        status = board_status(board, live)
        silent_ms = board.silent_ms_at(now_ns)
        stamp = dt.datetime.fromtimestamp(self._clock.wall_ns() / 1e9, tz=dt.UTC)
        written = 0
        for component in self._components:
            drive = board.drive(component.name) or DriveSnapshot(component.name, component.node_id)
            for var_name, value in drive_values(drive, silent_ms).items():
                code = ua.StatusCodes.Good if var_name in _ALWAYS_GOOD else status.value
                key = (component.name, var_name)
                if self._shown.get(key) == (value, code):
                    continue
                await component.variables[var_name].write_value(
                    ua.DataValue(
                        ua.Variant(value, _TYPES[var_name]),
                        StatusCode=ua.StatusCode(code),
                        SourceTimestamp=stamp,
                    )
                )
                self._shown[key] = (value, code)
                written += 1
        return written

    async def follow(self, feed: Feed[DriveBoard]) -> None:
        """Show every board the feed publishes at once, and the ages at least every second."""
        changed = asyncio.Event()

        async def watch() -> None:
            async for _ in feed.follow():
                changed.set()

        async with asyncio.TaskGroup() as group:
            group.create_task(watch())
            while True:
                changed.clear()
                await self.show(feed.latest)
                waiter = asyncio.ensure_future(changed.wait())
                timer = asyncio.ensure_future(self._clock.sleep(DRIVE_REFRESH_S))
                try:
                    await asyncio.wait({waiter, timer}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    waiter.cancel()
                    timer.cancel()
