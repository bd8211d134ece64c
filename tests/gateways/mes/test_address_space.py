"""The MES server's address space as an MES integrator sees it: a snapshot of every browse path
under Machines/<CellName> with its node class and type, plus the values an MES reads first."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from asyncua import Node, ua

from tests.conftest import RunningCell, wait_for
from tests.gateways.mes.mes_support import (
    DI_URI,
    ISA95_URI,
    JOBS_URI,
    MACHINERY_URI,
    VENDOR_URI,
    Mes,
    connect,
    job_order,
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
