"""The MES server's address space: `Objects/Machines/<CellName>` on Machinery Job Management.

Built once at start, after the NodeSets are imported (DESIGN §9, notes/opcua-asyncua.md §2), in
the pattern of OPC 40001-1 §6.3 and the Machinery examples NodeSet: the building blocks are AddIns
of a `MachineryBuildingBlocks` folder, and Identification is also an AddIn of the machine itself:

    Machines/<CellName>                              (vendor namespace, BaseObjectType)
     ├─ HasAddIn Identification                      MachineIdentificationType (DI browse name)
     ├─ HasComponent MachineryBuildingBlocks         FolderType (Machinery browse name)
     │   ├─ HasAddIn Identification                  (the same node as above)
     │   ├─ HasAddIn JobManagement                   JobManagementType (its only reference)
     │   │   ├─ JobOrderControl                      ISA95JobOrderReceiverObjectType, 11 methods
     │   │   └─ JobOrderResults                      ISA95JobResponseProviderObjectType
     │   ├─ HasAddIn MachineryItemState              MachineryItemState_StateMachineType
     │   └─ HasAddIn MachineryOperationMode          MachineryOperationModeStateMachineType
     ├─ HasComponent Supervisor                      vendor: cell state, safety, PLC link, Stop
     └─ HasComponent Components                      MachineComponentsType: the CANopen drives
                                                     (gateways/mes/_drives.py)

asyncua's `instantiate` links what it makes with HasComponent (Organizes under a folder), so each
AddIn's link is replaced by HasAddIn. It copies only the declarations under JobManagementType, so
the optional receiver methods (with the declarations' arguments) and the optional
JobOrderResponseList are added here, each onto its instance. Placeholder declarations
(`<GroupIdentifier>`) are not instances and are removed. The three state machines are bound to
their types (gateways/mes/_statemachines.py) and show a state from the start: the cell's
NotAvailable and None until the first reading, JobOrderControl not active until the job list.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from asyncua import Node, Server, ua
from asyncua.common.instantiate_util import instantiate

from cell import JOB_ORDER_LIMITS, Settings
from gateways.mes._isa95 import structure
from gateways.mes._nodesets import DI_URI, ISA95_URI, JOBS_URI, MACHINERY_URI
from gateways.mes._statemachines import FiniteStateMachine

if TYPE_CHECKING:
    from gateways.mes._drives import DriveComponent

VENDOR_URI = "urn:cell-supervisor:opcua:cell"

RECEIVER_METHODS = (
    "Store",
    "StoreAndStart",
    "Update",
    "Start",
    "RevokeStart",
    "Pause",
    "Resume",
    "Stop",
    "Abort",
    "Cancel",
    "Clear",
)
RESULT_METHODS = ("RequestJobResponseByJobOrderID", "RequestJobResponseByJobOrderState")

_MACHINES_FOLDER = 1001  # Machinery: Objects/Machines
_MACHINE_IDENTIFICATION_TYPE = 1012  # Machinery
_ITEM_STATE_TYPE = 1002  # Machinery: MachineryItemState_StateMachineType
_OPERATION_MODE_TYPE = 1008  # Machinery: MachineryOperationModeStateMachineType
_JOB_MANAGEMENT_TYPE = 1003  # Machinery Jobs
_RECEIVER_TYPE = 1002  # ISA-95 Job Control: ISA95JobOrderReceiverObjectType
_RESPONSE_PROVIDER_TYPE = 1003  # ISA-95 Job Control: ISA95JobResponseProviderObjectType
STATUS_EVENT_TYPE = 1006  # ISA-95 Job Control: ISA95JobOrderStatusEventType


@dataclass(frozen=True, slots=True)
class Namespaces:
    """The namespace indexes the model uses."""

    di: int
    machinery: int
    isa95: int
    jobs: int
    vendor: int


@dataclass(frozen=True, slots=True)
class SupervisorNodes:
    """The vendor object's variables and its Stop and RequestFaultReset methods."""

    cell_state: Node
    robot_mode: Node
    active_program: Node
    safety_ok: Node
    safety_reasons: Node
    safety_stop_cause: Node
    safety_mode: Node
    plc_link_up: Node
    plc_data_age_ms: Node
    stop: Node
    request_fault_reset: Node


@dataclass(frozen=True, slots=True)
class MesNodes:
    """The nodes the server writes or binds after the address space is built."""

    ns: Namespaces
    cell: Node
    job_order_control: Node
    job_order_results: Node
    job_order_list: Node
    job_order_response_list: Node
    receiver_methods: dict[str, Node]
    result_methods: dict[str, Node]
    item_state: FiniteStateMachine  # MachineryItemState
    operation_mode: FiniteStateMachine  # MachineryOperationMode
    job_order_state: FiniteStateMachine  # JobOrderControl: the job order in focus
    supervisor: Node
    supervisor_nodes: SupervisorNodes
    # The drives under Components (gateways/mes/_drives.py), in config order.
    drives: tuple[DriveComponent, ...] = ()


async def namespaces(server: Server) -> Namespaces:
    """The companion namespaces (imported) and ours (registered here)."""
    uris = await server.get_namespace_array()
    vendor = await server.register_namespace(VENDOR_URI)
    return Namespaces(
        di=uris.index(DI_URI),
        machinery=uris.index(MACHINERY_URI),
        isa95=uris.index(ISA95_URI),
        jobs=uris.index(JOBS_URI),
        vendor=vendor,
    )


async def _instantiate(parent: Node, type_node: Node, name: ua.QualifiedName, idx: int) -> Node:
    nodes = await instantiate(
        parent, type_node, bname=name, dname=ua.LocalizedText(name.Name), idx=idx
    )
    node: Node = nodes[0]
    await _drop_placeholders(node)
    return node


async def _add_in(parent: Node, node: Node, made_by: int) -> None:
    """Link `node` from `parent` with HasAddIn instead of the `made_by` reference
    `instantiate` made, so that it is referenced from there once."""
    await parent.delete_reference(node.nodeid, made_by, forward=True, bidirectional=True)
    await parent.add_reference(node.nodeid, ua.ObjectIds.HasAddIn, forward=True, bidirectional=True)


async def _drop_placeholders(node: Node) -> None:
    for child in await node.get_children():
        name = (await child.read_browse_name()).Name
        if name.startswith("<") and name.endswith(">"):
            await child.delete(delete_references=True, recursive=True)


async def _copy_method(owner: Node, type_node: Node, name: str, type_ns: int, path: str) -> Node:
    """Add an optional method of the type to the instance, with the declaration's arguments
    (bound by the server afterwards)."""
    declaration = await type_node.get_child(f"{type_ns}:{name}")
    arguments: dict[str, list[ua.Argument]] = {}
    for kind in ("InputArguments", "OutputArguments"):
        try:
            arguments[kind] = list(await (await declaration.get_child(f"0:{kind}")).read_value())
        except ua.UaError:
            arguments[kind] = []
    method: Node = await owner.add_method(
        ua.NodeId(path, owner.nodeid.NamespaceIndex),
        ua.QualifiedName(name, type_ns),
        _unbound,
        arguments["InputArguments"],
        arguments["OutputArguments"],
    )
    return method


async def _copy_array_variable(
    owner: Node, type_node: Node, name: str, type_ns: int, path: str
) -> Node:
    """Add an optional array variable of the type to the instance (empty, the declared type)."""
    declaration = await type_node.get_child(f"{type_ns}:{name}")
    variable: Node = await owner.add_variable(
        ua.NodeId(path, owner.nodeid.NamespaceIndex),
        ua.QualifiedName(name, type_ns),
        ua.Variant([], ua.VariantType.ExtensionObject),
        datatype=await declaration.read_data_type(),
    )
    await variable.write_value_rank(1)
    await variable.write_array_dimensions([0])
    return variable


async def _write_identification(identification: Node, settings: Settings, ns: Namespaces) -> None:
    values = {
        "Manufacturer": ua.LocalizedText("Cell supervisor project"),
        "Model": ua.LocalizedText("Robot cell (simulated)" if settings.sim else "Robot cell"),
        "SerialNumber": settings.cell_name,
        "ProductInstanceUri": f"urn:cell-supervisor:machine:{settings.cell_name}",
        "ComponentName": ua.LocalizedText(settings.cell_name),
    }
    for name, value in values.items():
        variable = await identification.get_child(f"{ns.di}:{name}")
        await variable.write_value(value)


async def _supervisor(cell: Node, ns: Namespaces, cell_name: str) -> tuple[Node, SupervisorNodes]:
    idx = ns.vendor
    base = f"{cell_name}.Supervisor"
    supervisor = await cell.add_object(ua.NodeId(base, idx), ua.QualifiedName("Supervisor", idx))
    safety = await supervisor.add_object(
        ua.NodeId(f"{base}.Safety", idx), ua.QualifiedName("Safety", idx)
    )
    link = await supervisor.add_object(
        ua.NodeId(f"{base}.PlcLink", idx), ua.QualifiedName("PlcLink", idx)
    )

    async def variable(parent: Node, path: str, name: str, value: ua.Variant) -> Node:
        return await parent.add_variable(
            ua.NodeId(f"{base}.{path}", idx), ua.QualifiedName(name, idx), value
        )

    nodes = SupervisorNodes(
        cell_state=await variable(
            supervisor, "CellState", "CellState", ua.Variant("unknown", ua.VariantType.String)
        ),
        robot_mode=await variable(
            supervisor, "RobotMode", "RobotMode", ua.Variant("disconnected", ua.VariantType.String)
        ),
        active_program=await variable(
            supervisor, "ActiveProgram", "ActiveProgram", ua.Variant(0, ua.VariantType.UInt16)
        ),
        safety_ok=await variable(
            safety, "Safety.Ok", "Ok", ua.Variant(False, ua.VariantType.Boolean)
        ),
        safety_reasons=await variable(
            safety, "Safety.Reasons", "Reasons", ua.Variant([], ua.VariantType.String)
        ),
        safety_stop_cause=await variable(
            safety, "Safety.StopCause", "StopCause", ua.Variant("unknown", ua.VariantType.String)
        ),
        safety_mode=await variable(
            safety, "Safety.Mode", "Mode", ua.Variant("unknown", ua.VariantType.String)
        ),
        plc_link_up=await variable(
            link, "PlcLink.Up", "Up", ua.Variant(False, ua.VariantType.Boolean)
        ),
        plc_data_age_ms=await variable(
            link, "PlcLink.DataAgeMs", "DataAgeMs", ua.Variant(0, ua.VariantType.UInt32)
        ),
        stop=await supervisor.add_method(
            ua.NodeId(f"{base}.Stop", idx),
            ua.QualifiedName("Stop", idx),
            _unbound,
            [],
            [
                _argument("Accepted", ua.VariantType.Boolean, "the PLC carried the stop out"),
                _argument("Detail", ua.VariantType.String, "what became of it, in words"),
            ],
        ),
        # Only asks: a person approves it at the console before the robot's fault is reset.
        request_fault_reset=await supervisor.add_method(
            ua.NodeId(f"{base}.RequestFaultReset", idx),
            ua.QualifiedName("RequestFaultReset", idx),
            _unbound,
            [],
            [
                _argument("Accepted", ua.VariantType.Boolean, "the request waits for approval"),
                _argument(
                    "ApprovalId", ua.VariantType.String, "the request, as the console shows it"
                ),
                _argument("Detail", ua.VariantType.String, "what became of it, in words"),
            ],
        ),
    )
    return supervisor, nodes


async def _unbound(parent: ua.NodeId) -> ua.StatusCode:
    return ua.StatusCode(ua.StatusCodes.BadNothingToDo)


def _argument(name: str, kind: ua.VariantType, description: str) -> ua.Argument:
    argument = ua.Argument()
    argument.Name = name
    argument.DataType = ua.NodeId(kind.value)
    argument.ValueRank = -1
    argument.ArrayDimensions = []
    argument.Description = ua.LocalizedText(description)
    return argument


async def _write_work_master(control: Node, settings: Settings, ns: Namespaces) -> None:
    work_master = structure("ISA95WorkMasterDataType")
    # The MES picks a program by its ID (the number, as text); the Description is its name.
    programs = [
        work_master(ID=str(spec.number), Description=ua.LocalizedText(spec.name))
        for spec in settings.programs
    ]
    node = await control.get_child(f"{ns.isa95}:WorkMaster")
    await node.write_value(ua.Variant(programs, ua.VariantType.ExtensionObject))
    limit = await control.get_child(f"{ns.isa95}:MaxDownloadableJobOrders")
    await limit.write_value(
        ua.Variant(min(JOB_ORDER_LIMITS.job_orders_max, 0xFFFF), ua.VariantType.UInt16)
    )
    for name in (
        "MaterialClassID",
        "MaterialDefinitionID",
        "EquipmentID",
        "PhysicalAssetID",
        "PersonnelID",
    ):
        empty = await control.get_child(f"{ns.isa95}:{name}")
        await empty.write_value(ua.Variant([], ua.VariantType.String))


async def build_address_space(server: Server, settings: Settings) -> MesNodes:
    """Create the cell's nodes; methods are bound afterwards by the server (`link_method`)."""
    ns = await namespaces(server)
    idx = ns.vendor
    name = settings.cell_name
    machines = server.get_node(ua.NodeId(_MACHINES_FOLDER, ns.machinery))
    cell = await machines.add_object(ua.NodeId(name, idx), ua.QualifiedName(name, idx))
    identification = await _instantiate(
        cell,
        server.get_node(ua.NodeId(_MACHINE_IDENTIFICATION_TYPE, ns.machinery)),
        ua.QualifiedName("Identification", ns.di),
        idx,
    )
    await _add_in(cell, identification, ua.ObjectIds.HasComponent)
    await _write_identification(identification, settings, ns)
    blocks = await cell.add_folder(
        ua.NodeId(f"{name}.MachineryBuildingBlocks", idx),
        ua.QualifiedName("MachineryBuildingBlocks", ns.machinery),
    )
    # OPC 40001-1 §6.3: Identification is referenced from the machine and, in addition, from
    # MachineryBuildingBlocks; every other building block from MachineryBuildingBlocks only.
    await blocks.add_reference(identification.nodeid, ua.ObjectIds.HasAddIn)
    management = await _instantiate(
        blocks,
        server.get_node(ua.NodeId(_JOB_MANAGEMENT_TYPE, ns.jobs)),
        ua.QualifiedName("JobManagement", ns.jobs),
        idx,
    )
    await _add_in(blocks, management, ua.ObjectIds.Organizes)
    control = await management.get_child(f"{ns.jobs}:JobOrderControl")
    results = await management.get_child(f"{ns.jobs}:JobOrderResults")
    receiver_type = server.get_node(ua.NodeId(_RECEIVER_TYPE, ns.isa95))
    provider_type = server.get_node(ua.NodeId(_RESPONSE_PROVIDER_TYPE, ns.isa95))
    receiver_methods: dict[str, Node] = {}
    for method in RECEIVER_METHODS:
        try:
            receiver_methods[method] = await control.get_child(f"{ns.isa95}:{method}")
        except ua.UaError:
            receiver_methods[method] = await _copy_method(
                control, receiver_type, method, ns.isa95, f"{name}.JobOrderControl.{method}"
            )
    result_methods: dict[str, Node] = {}
    for method in RESULT_METHODS:
        try:
            result_methods[method] = await results.get_child(f"{ns.isa95}:{method}")
        except ua.UaError:
            result_methods[method] = await _copy_method(
                results, provider_type, method, ns.isa95, f"{name}.JobOrderResults.{method}"
            )
    try:
        response_list = await results.get_child(f"{ns.isa95}:JobOrderResponseList")
    except ua.UaError:
        response_list = await _copy_array_variable(
            results,
            provider_type,
            "JobOrderResponseList",
            ns.isa95,
            f"{name}.JobOrderResults.JobOrderResponseList",
        )
    job_order_list = await control.get_child(f"{ns.isa95}:JobOrderList")
    await job_order_list.write_value(ua.Variant([], ua.VariantType.ExtensionObject))
    await response_list.write_value(ua.Variant([], ua.VariantType.ExtensionObject))
    await _write_work_master(control, settings, ns)
    item_state_type = server.get_node(ua.NodeId(_ITEM_STATE_TYPE, ns.machinery))
    item_state_node = await _instantiate(
        blocks, item_state_type, ua.QualifiedName("MachineryItemState", ns.machinery), idx
    )
    await _add_in(blocks, item_state_node, ua.ObjectIds.Organizes)
    mode_type = server.get_node(ua.NodeId(_OPERATION_MODE_TYPE, ns.machinery))
    mode_node = await _instantiate(
        blocks, mode_type, ua.QualifiedName("MachineryOperationMode", ns.machinery), idx
    )
    await _add_in(blocks, mode_node, ua.ObjectIds.Organizes)
    item_state = await FiniteStateMachine.bind(item_state_node, item_state_type)
    await item_state.show("NotAvailable")  # no reading of the cell yet
    operation_mode = await FiniteStateMachine.bind(mode_node, mode_type)
    await operation_mode.show("None")
    job_order_state = await FiniteStateMachine.bind(control, receiver_type, metadata=True)
    await job_order_state.show_not_active()  # until the job feed's first listing
    supervisor, supervisor_nodes = await _supervisor(cell, ns, name)
    return MesNodes(
        ns=ns,
        cell=cell,
        job_order_control=control,
        job_order_results=results,
        job_order_list=job_order_list,
        job_order_response_list=response_list,
        receiver_methods=receiver_methods,
        result_methods=result_methods,
        item_state=item_state,
        operation_mode=operation_mode,
        job_order_state=job_order_state,
        supervisor=supervisor,
        supervisor_nodes=supervisor_nodes,
    )
