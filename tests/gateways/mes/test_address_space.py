"""The MES server's address space as an MES integrator sees it: a snapshot of every browse path
under Machines/<CellName> with the reference that leads there, its node class and type, plus the
values an MES reads first."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import httpx
import pytest
from asyncua import Node, ua

from tests.conftest import RunningCell, wait_for
from tests.gateways.mes.mes_support import (
    DI_URI,
    ISA95_URI,
    JOBS_URI,
    MACHINERY_URI,
    RS_NO_ANSWER_IN_TIME,
    RS_OK,
    RS_UNABLE_TO_ACCEPT,
    VENDOR_URI,
    Mes,
    connect,
    eventually,
    job_order,
    return_status,
)

pytestmark = pytest.mark.timeout(90)

SNAPSHOT = Path(__file__).with_name("address_space.json")
# `CELL_UPDATE_SNAPSHOTS=1 pytest tests/gateways/mes/test_address_space.py` rewrites it.
UPDATE = os.environ.get("CELL_UPDATE_SNAPSHOTS") == "1"
ALIASES = {
    "http://opcfoundation.org/UA/": "UA",
    DI_URI: "DI",
    MACHINERY_URI: "Machinery",
    ISA95_URI: "ISA95",
    JOBS_URI: "Jobs",
    VENDOR_URI: "Cell",
}


async def _tree(mes: Mes) -> list[dict[str, str]]:
    uris = await mes.client.get_namespace_array()
    type_names: dict[ua.NodeId, str] = {}

    def named(name: ua.QualifiedName) -> str:
        return f"{ALIASES.get(uris[name.NamespaceIndex], uris[name.NamespaceIndex])}:{name.Name}"

    async def type_name(node_id: ua.NodeId) -> str:
        if node_id.is_null():
            return ""
        if node_id not in type_names:
            type_names[node_id] = named(await mes.client.get_node(node_id).read_browse_name())
        return type_names[node_id]

    rows: list[dict[str, str]] = []
    seen: set[ua.NodeId] = set()
    reference_names: dict[ua.NodeId, str] = {}

    async def reference_name(node_id: ua.NodeId) -> str:
        if node_id not in reference_names:
            name = await mes.client.get_node(node_id).read_browse_name()
            reference_names[node_id] = name.Name
        return reference_names[node_id]

    async def walk(node: Node, path: str) -> None:
        references = await node.get_references(
            refs=ua.ObjectIds.HierarchicalReferences, direction=ua.BrowseDirection.Forward
        )
        for ref in references:
            child = ref.NodeId.to_nodeid() if hasattr(ref.NodeId, "to_nodeid") else ref.NodeId
            child_path = f"{path}/{named(ref.BrowseName)}"
            rows.append(
                {
                    "path": child_path,
                    "reference": await reference_name(ref.ReferenceTypeId),
                    "class": ref.NodeClass.name,
                    "type": await type_name(ref.TypeDefinition),
                }
            )
            if child in seen:
                continue
            seen.add(child)
            await walk(mes.client.get_node(child), child_path)

    await walk(mes.cell, "")
    return sorted(rows, key=lambda row: (row["path"], row["class"]))


async def test_the_address_space_matches_the_snapshot(shared_cell: RunningCell) -> None:
    async with connect(shared_cell) as mes:
        tree = await _tree(mes)
    if UPDATE:
        lines = ",\n".join(f"  {json.dumps(row)}" for row in tree)
        SNAPSHOT.write_text(f"[\n{lines}\n]\n")
    assert tree == json.loads(SNAPSHOT.read_text()), (
        "the MES address space changed: plant MES integrations browse it. If the change is "
        "meant, rerun with CELL_UPDATE_SNAPSHOTS=1 and commit tests/gateways/mes/address_space.json"
    )
    paths = {row["path"] for row in tree}
    # Each building block is an AddIn (OPC 40001-1 §6.3), JobManagement referenced once.
    by_path = {(row["path"], row["reference"]) for row in tree}
    for block in (
        "/DI:Identification",
        "/Machinery:MachineryBuildingBlocks/DI:Identification",
        "/Machinery:MachineryBuildingBlocks/Jobs:JobManagement",
        "/Machinery:MachineryBuildingBlocks/Machinery:MachineryItemState",
        "/Machinery:MachineryBuildingBlocks/Machinery:MachineryOperationMode",
    ):
        assert (block, "HasAddIn") in by_path, block
    assert [row["path"] for row in tree].count(
        "/Machinery:MachineryBuildingBlocks/Jobs:JobManagement"
    ) == 1
    control = "/Machinery:MachineryBuildingBlocks/Jobs:JobManagement/Jobs:JobOrderControl"
    for method in (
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
    ):
        assert f"{control}/ISA95:{method}" in paths
    results = "/Machinery:MachineryBuildingBlocks/Jobs:JobManagement/Jobs:JobOrderResults"
    assert f"{results}/ISA95:RequestJobResponseByJobOrderID" in paths
    assert f"{results}/ISA95:RequestJobResponseByJobOrderState" in paths
    assert f"{results}/ISA95:JobOrderResponseList" in paths
    assert not [p for p in paths if "<" in p], "placeholders are not instances"


async def _references(mes: Mes, node: Node, direction: ua.BrowseDirection) -> list[tuple[str, str]]:
    """(reference type, browse name) of every hierarchical reference of `node`, as browsed."""
    found: list[tuple[str, str]] = []
    for ref in await node.get_references(
        refs=ua.ObjectIds.HierarchicalReferences, direction=direction
    ):
        kind = await mes.client.get_node(ref.ReferenceTypeId).read_browse_name()
        found.append((kind.Name, ref.BrowseName.Name))
    return sorted(found)


async def test_the_building_blocks_are_add_ins_each_referenced_as_the_spec_says(
    shared_cell: RunningCell,
) -> None:
    """OPC 40001-1 §6.3: the machine has Identification as an AddIn and a MachineryBuildingBlocks
    folder (HasComponent) whose AddIns are all the building blocks, Identification included;
    OPC 40001-3: JobManagement is one of them, referenced from there and nowhere else."""
    async with connect(shared_cell) as mes:
        machinery, jobs, di = mes.ns[MACHINERY_URI], mes.ns[JOBS_URI], mes.ns[DI_URI]
        forward, inverse = ua.BrowseDirection.Forward, ua.BrowseDirection.Inverse
        from_cell = await _references(mes, mes.cell, forward)
        assert ("HasAddIn", "Identification") in from_cell
        assert ("HasComponent", "MachineryBuildingBlocks") in from_cell
        assert [name for _, name in from_cell].count("Identification") == 1
        assert not [kind for kind, _ in from_cell if kind == "Organizes"]

        blocks = await mes.cell.get_child(f"{machinery}:MachineryBuildingBlocks")
        assert await blocks.read_type_definition() == ua.NodeId(ua.ObjectIds.FolderType)
        assert await _references(mes, blocks, forward) == [
            ("HasAddIn", "Identification"),
            ("HasAddIn", "JobManagement"),
            ("HasAddIn", "MachineryItemState"),
            ("HasAddIn", "MachineryOperationMode"),
        ]
        expected_names = {
            "Identification": di,
            "JobManagement": jobs,
            "MachineryItemState": machinery,
            "MachineryOperationMode": machinery,
        }
        for name, namespace in expected_names.items():
            node = await blocks.get_child(f"{namespace}:{name}")
            parents = await _references(mes, node, inverse)
            if name == "Identification":  # from the machine, and in addition from the folder
                cell_name = shared_cell.settings.cell_name
                assert parents == sorted(
                    [("HasAddIn", cell_name), ("HasAddIn", "MachineryBuildingBlocks")]
                )
                assert node.nodeid == (await mes.cell.get_child(f"{di}:{name}")).nodeid
            else:
                assert parents == [("HasAddIn", "MachineryBuildingBlocks")], name
        management = await blocks.get_child(f"{jobs}:JobManagement")
        assert await _references(mes, management, forward) == [
            ("HasComponent", "JobOrderControl"),
            ("HasComponent", "JobOrderResults"),
        ]

        # The Machinery state machines: a state from the start, and the last transition.
        item_state = await blocks.get_child(f"{machinery}:MachineryItemState")
        current = await _value(item_state, "0:CurrentState")
        number = await _value(item_state, "0:CurrentState", "0:Number")
        state_id = await _value(item_state, "0:CurrentState", "0:Id")
        assert current.Text in {"NotExecuting", "Executing"}
        assert (await mes.client.get_node(state_id).read_browse_name()).Name == current.Text
        assert number == {"NotExecuting": 2, "Executing": 3}[current.Text]
        last = await _value(item_state, "0:LastTransition")
        assert last.Text.endswith(f"To{current.Text}"), "the transition into the current state"
        available = await _value(item_state, "0:AvailableStates")
        assert state_id in available and len(available) == 4


def _pending(client: httpx.Client, job_id: str) -> Any:
    response = client.get("/api/approvals")
    assert response.status_code == 200, response.text
    mine = [a for a in response.json() if a["job_id"] == job_id and a["state"] == "pending"]
    return mine[0] if mine else None


def _approve(cell: RunningCell, job_id: str) -> None:
    op1, op2 = cell.client("op1", "op1-sim"), cell.client("op2", "op2-sim")
    approval = wait_for(lambda: _pending(op1, job_id), 10, what="a pending approval")
    assert op2.post("/api/seat/take").status_code == 200
    try:
        signed = op2.post(f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"})
        assert signed.status_code == 200, signed.text
    finally:
        op2.post("/api/seat/release")


class _CurrentStates:
    """What a client subscribed to JobOrderControl's CurrentState was told: text or status."""

    def __init__(self) -> None:
        self.seen: list[str] = []

    def datachange_notification(self, node: Node, value: Any, data: Any) -> None:
        shown = data.monitored_item.Value
        if shown.StatusCode is not None and not shown.StatusCode.is_good():
            self.seen.append(shown.StatusCode.name)
        else:
            self.seen.append(value.Text)


async def _current_state(mes: Mes) -> tuple[str, Any, Any]:
    """JobOrderControl's CurrentState as read now: text (or the status name), Number and Id."""
    current = await mes.control.get_child("0:CurrentState")
    read = await current.read_data_value(raise_on_bad_status=False)
    if not read.StatusCode.is_good():
        return read.StatusCode.name, None, None
    number = await (await current.get_child("0:Number")).read_value()
    state_id = await (await current.get_child("0:Id")).read_value()
    return read.Value.Value.Text, number, state_id


async def test_job_order_control_shows_the_job_state_and_events_say_state_and_severity(
    shared_cell: RunningCell,
) -> None:
    """A job stored, started, approved, paused, aborted and cleared: JobOrderControl's
    CurrentState (text, Number, Id) follows it for a reading and a subscribed client; each
    status event carries its state and a Severity by it, and the removal reports EndState."""
    wait_for(lambda: shared_cell.status()["safety"]["ok"], 15, what="safe")
    async with connect(shared_cell, events=True) as mes:
        assert await mes.job_list() == []
        assert (await _current_state(mes))[0] == "BadStateNotActive", "no job order, no state"
        states = _CurrentStates()
        subscription = await mes.client.create_subscription(20, states)
        await subscription.subscribe_data_change(await mes.control.get_child("0:CurrentState"))
        receiver_type = mes.client.get_node(ua.NodeId(1002, mes.ns[ISA95_URI]))
        numbers = {"NotAllowedToStart": 1, "AllowedToStart": 2, "Running": 3}
        numbers |= {"Interrupted": 4, "Ended": 5, "Aborted": 6}

        async def shows(state: str) -> bool:
            text, number, state_id = await _current_state(mes)
            if text != state:
                return False
            declared = await receiver_type.get_child(mes.isa(state))
            assert (number, state_id) == (numbers[state], declared.nodeid)
            return True

        job_id = "FOCUS-1"
        assert return_status(await mes.store(job_order(job_id, program="2", runs=50))) == RS_OK
        await eventually(lambda: shows("NotAllowedToStart"), 5, "NotAllowedToStart", 0.05)
        await _steer(mes, "Start", job_id)
        await eventually(lambda: shows("AllowedToStart"), 5, "AllowedToStart", 0.05)
        _approve(shared_cell, job_id)
        await eventually(lambda: shows("Running"), 15, "Running", 0.05)
        await _steer(mes, "Pause", job_id)
        await eventually(lambda: shows("Interrupted"), 5, "Interrupted", 0.05)
        await _steer(mes, "Abort", job_id)
        await eventually(lambda: shows("Aborted"), 5, "Aborted", 0.05)
        await _steer(mes, "Clear", job_id)
        await eventually(lambda: _removal_seen(mes, job_id), 5, "the removal event", 0.05)
        assert (await _current_state(mes))[0] == "BadStateNotActive", "the list is empty again"
        await eventually(lambda: _ends_with(states.seen, "BadStateNotActive"), 5, "told", 0.05)

        # The subscribed client was told every state, in order, each once.
        assert _deduplicated(states.seen) == [
            "BadStateNotActive",
            "NotAllowedToStart",
            "AllowedToStart",
            "Running",
            "Interrupted",
            "Aborted",
            "BadStateNotActive",
        ]
        assert len(states.seen) == len(_deduplicated(states.seen)), "no write without a change"

        events = [e for e in mes.events if e.JobOrder.JobOrderID == job_id]
        told = [
            (e.JobState[0].StateText.Text, e.JobState[0].StateNumber, e.Severity) for e in events
        ]
        assert _deduplicated(told) == [
            ("NotAllowedToStart", 1, 100),
            ("AllowedToStart", 2, 100),  # Waiting, then Ready once approved
            ("Running", 3, 100),
            ("Interrupted", 4, 300),  # Held: paused on request
            ("Aborted", 6, 700),
            ("EndState", 0, 100),  # removed by Clear: not Aborted a second time
        ]
        assert told.count(("EndState", 0, 100)) == 1
        for event in events:
            if event.JobResponse is not None:
                assert event.JobResponse.JobState == event.JobState, "the spec: identical"
        removal = events[-1]
        assert "removed" in removal.Message.Text
        assert removal.JobResponse is not None, "an aborted job's results go with it"
        assert removal.JobState[0].BrowsePath.Elements == []

        # Leave the shared cell as found: the aborted program has stopped.
        machinery = mes.ns[MACHINERY_URI]
        item_state = await mes.cell.get_child(
            [f"{machinery}:MachineryBuildingBlocks", f"{machinery}:MachineryItemState"]
        )

        async def idle() -> bool:
            return bool((await _value(item_state, "0:CurrentState")).Text == "NotExecuting")

        await eventually(idle, 15, "the cell idle again", 0.1)


async def _steer(mes: Mes, method: str, job_id: str) -> None:
    """Call a JobOrderControl method; an answer late from the jobs service (it still goes
    on, gateways/mes/_server.py) is as good here, the state read afterwards is the proof."""
    late = RS_UNABLE_TO_ACCEPT | RS_NO_ANSWER_IN_TIME
    assert return_status(await mes.control_call(method, job_id)) in (RS_OK, late), method


async def _removal_seen(mes: Mes, job_id: str) -> bool:
    return any(
        e.JobOrder.JobOrderID == job_id and "removed" in (e.Message.Text or "") for e in mes.events
    )


async def _ends_with(seen: list[str], last: str) -> bool:
    return bool(seen) and seen[-1] == last


def _deduplicated(items: list[Any]) -> list[Any]:
    """`items` without consecutive repeats."""
    kept: list[Any] = []
    for item in items:
        if not kept or kept[-1] != item:
            kept.append(item)
    return kept


async def _value(node: Node, *path: str) -> Any:
    return await (await node.get_child(list(path))).read_value()


async def test_what_an_mes_reads_first(shared_cell: RunningCell) -> None:
    wait_for(lambda: shared_cell.status()["safety"]["ok"], 15, what="safe")
    async with connect(shared_cell) as mes:
        isa, di, machinery = mes.ns[ISA95_URI], mes.ns[DI_URI], mes.ns[MACHINERY_URI]
        vendor = mes.ns[VENDOR_URI]
        # Each program by its number, named in its Description as the console names it.
        programs = await _value(mes.control, f"{isa}:WorkMaster")
        assert [(p.ID, p.Description.Text) for p in programs] == [
            ("1", "pick-and-place"),
            ("2", "palletize"),
            ("3", "machine-tend"),
            ("4", "inspect"),
            ("5", "deburr"),
            ("6", "long-weld"),
        ]
        assert await _value(mes.control, f"{isa}:MaxDownloadableJobOrders") == 1000
        name = shared_cell.settings.cell_name
        assert await _value(mes.cell, f"{di}:Identification", f"{di}:SerialNumber") == name
        manufacturer = await _value(mes.cell, f"{di}:Identification", f"{di}:Manufacturer")
        assert manufacturer.Text
        blocks = f"{machinery}:MachineryBuildingBlocks"
        state = await _value(mes.cell, blocks, f"{machinery}:MachineryItemState", "0:CurrentState")
        assert state.Text in {"NotExecuting", "Executing"}
        mode = await _value(
            mes.cell, blocks, f"{machinery}:MachineryOperationMode", "0:CurrentState"
        )
        assert mode.Text == "Processing"  # the sim cell runs in automatic
        supervisor = f"{vendor}:Supervisor"
        assert await _value(mes.cell, supervisor, f"{vendor}:Safety", f"{vendor}:Ok") is True
        assert await _value(mes.cell, supervisor, f"{vendor}:Safety", f"{vendor}:Reasons") == []
        assert await _value(mes.cell, supervisor, f"{vendor}:PlcLink", f"{vendor}:Up") is True

        # The vendor Stop goes to the PLC gateway's stop capability at once.
        owner = await mes.cell.get_child([supervisor])
        stop = await owner.get_child(f"{vendor}:Stop")
        request = ua.CallMethodRequest(ObjectId=owner.nodeid, MethodId=stop.nodeid)
        answer = (await mes.client.uaclient.call([request]))[0]
        assert answer.StatusCode.is_good(), answer.StatusCode
        assert isinstance(answer.OutputArguments[0].Value, bool)
        assert answer.OutputArguments[1].Value


async def test_a_viewer_reads_but_may_not_call(shared_cell: RunningCell) -> None:
    async with connect(shared_cell, user=None) as anonymous:  # anonymous is a viewer in --sim
        assert await anonymous.job_list() is not None
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await anonymous.control_call("Start", "ANY")
        assert refused.value.code == ua.StatusCodes.BadUserAccessDenied


async def test_a_viewer_account_calling_store_is_refused_and_nothing_is_stored(
    shared_cell: RunningCell,
) -> None:
    async with connect(shared_cell, user="viewer", password="viewer-sim") as viewer:
        before = await viewer.job_list()
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await viewer.store(job_order("VIEWER-1"))
        assert refused.value.code == ua.StatusCodes.BadUserAccessDenied
        assert await viewer.job_list() == before
    jobs = shared_cell.client().get("/api/jobs").json()
    assert all(job["id"] != "VIEWER-1" for job in jobs)
