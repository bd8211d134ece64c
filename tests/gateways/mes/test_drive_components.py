"""The drives as Machinery components in the MES model (in process, on a fake clock): one
component per configured drive with its Identification, values from the board, Good while the
gateway stands behind it, Bad while it does not, and only changes written."""

from __future__ import annotations

import dataclasses
from collections.abc import AsyncIterator

import pytest
from asyncua import ua

from cell import Cia402State, FakeClock, Settings, load_settings
from gateways.mes._drives import DriveWriter
from gateways.mes._nodesets import nodeset_dir
from gateways.mes._server import MesModel, load_model
from tests.alarms.drive_support import board, emcy, healthy

pytestmark = pytest.mark.timeout(60)
OVER_CURRENT = emcy(0x2310, 0x03, "Continuous over-current")


@pytest.fixture(scope="module")
def settings() -> Settings:
    """A simulated cell with the default drives (conveyor node 2, gripper node 3)."""
    return dataclasses.replace(load_settings(None, {}), sim=True)


@pytest.fixture
async def model(settings: Settings) -> AsyncIterator[MesModel]:
    """The information model, built and not served."""
    yield await load_model(settings, nodeset_dir())


async def _value(model: MesModel, drive: int, name: str) -> ua.DataValue:
    node = model.nodes.drives[drive].variables[name]
    value: ua.DataValue = await node.read_data_value(raise_on_bad_status=False)
    return value


async def test_each_drive_is_a_component_with_identification_and_read_only_state(
    model: MesModel, settings: Settings
) -> None:
    ns = model.nodes.ns
    components = await model.nodes.cell.get_child(f"{ns.machinery}:Components")
    type_node = await components.read_type_definition()
    assert type_node == ua.NodeId(1006, ns.machinery)  # MachineComponentsType
    names = [(await c.read_browse_name()).Name for c in await components.get_children()]
    assert names == ["conveyor", "gripper"]
    gripper = await components.get_child(f"{ns.vendor}:gripper")
    addins = await gripper.get_referenced_nodes(ua.ObjectIds.HasAddIn)
    assert [(await n.read_browse_name()).Name for n in addins] == ["Identification"]
    component_name = await addins[0].get_child(f"{ns.di}:ComponentName")
    assert (await component_name.read_value()).Text == "gripper"
    node_id = await gripper.get_child(f"{ns.vendor}:NodeId")
    assert await node_id.read_value() == 3
    for variable in model.nodes.drives[1].variables.values():
        access = await variable.read_attribute(ua.AttributeIds.UserAccessLevel)
        assert access.Value.Value & ua.AccessLevel.CurrentWrite.mask == 0
    assert await gripper.get_methods() == []


async def test_values_follow_the_board_good_while_live_bad_while_lost(model: MesModel) -> None:
    clock = FakeClock(monotonic_ns=1_000_000)
    writer = DriveWriter(model.nodes.drives, clock, data_age_limit_ms=500)
    faulted = healthy("gripper", 3, state=Cia402State.FAULT, last_emcy=OVER_CURRENT)
    live = dataclasses.replace(board(faulted), checked_at_mono_ns=clock.monotonic_ns())
    assert await writer.show(live) > 0
    code = await _value(model, 1, "LastEmcyCode")
    assert code.Value.Value == 0x2310 and code.StatusCode.is_good()
    assert (await _value(model, 1, "LastEmcyText")).Value.Value == "Continuous over-current"
    emcy_time = (await _value(model, 1, "LastEmcyTime")).Value.Value
    assert emcy_time.timestamp() == pytest.approx(OVER_CURRENT.at_ns / 1e9)
    assert (await _value(model, 1, "Cia402State")).Value.Value == "fault"
    assert (await _value(model, 1, "Healthy")).Value.Value is False
    assert (await _value(model, 0, "Healthy")).Value.Value is True
    assert (await _value(model, 0, "NmtState")).Value.Value == "operational"
    assert await writer.show(live) == 0  # nothing changed, nothing written
    await clock.advance(0.2)
    # A live board's heartbeat age grows by the time since the gateway checked it.
    assert await writer.show(live) == 2
    assert (await _value(model, 0, "HeartbeatAgeMs")).Value.Value == 240
    await clock.advance(0.4)
    await writer.show(live.lost("nothing from gateways.canopen for 600 ms"))
    lost = await _value(model, 0, "NmtState")
    assert lost.StatusCode.value == ua.StatusCodes.BadNoCommunication
    assert (await _value(model, 0, "NodeId")).StatusCode.is_good()
    healthy_lost = await _value(model, 0, "Healthy")
    assert healthy_lost.StatusCode.is_good() and healthy_lost.Value.Value is False
    bus_down = dataclasses.replace(board(bus_up=False), checked_at_mono_ns=clock.monotonic_ns())
    await writer.show(bus_down)
    down = await _value(model, 1, "HeartbeatFresh")
    assert down.StatusCode.value == ua.StatusCodes.BadCommunicationError
