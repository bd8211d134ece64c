"""The drives in the MES's OPC UA model on a real `cell run --sim`: a plant client browses
Machines/<Cell>/Components by browse names alone, reads Good values, sees a data change when a
simulated drive sends an EMCY, and may not write."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Any

import pytest
from asyncua import Node, ua

from tests.conftest import RunningCell, make_sim_settings, start_cell
from tests.gateways.mes.mes_support import connect, eventually
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def drive_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One `cell run --sim` with its simulated drives."""
    folder = tmp_path_factory.mktemp("mes-drives")
    settings = make_sim_settings(folder / "state")
    with start_cell(settings, folder / "cell-run.log") as cell:
        yield cell


class _Changes:
    """Collects data changes as a subscription handler."""

    def __init__(self) -> None:
        self.values: list[Any] = []

    def datachange_notification(self, node: Node, value: Any, data: Any) -> None:
        """asyncua's data-change callback."""
        self.values.append(value)


async def test_a_plant_client_sees_both_drives_and_an_emcy_as_a_data_change(
    drive_cell: RunningCell,
) -> None:
    async with connect(drive_cell) as mes:
        machinery = mes.ns["http://opcfoundation.org/UA/Machinery/"]
        vendor = mes.ns["urn:cell-supervisor:opcua:cell"]
        components = await mes.cell.get_child(f"{machinery}:Components")
        drives = {
            (await child.read_browse_name()).Name: child
            for child in await components.get_children()
        }
        assert set(drives) == {"conveyor", "gripper"}

        async def read(drive: str, name: str) -> ua.DataValue:
            node = await drives[drive].get_child(f"{vendor}:{name}")
            value: ua.DataValue = await node.read_data_value(raise_on_bad_status=False)
            return value

        async def operational() -> bool:
            for drive in drives:
                nmt = await read(drive, "NmtState")
                fresh = await read(drive, "HeartbeatFresh")
                if not (nmt.StatusCode.is_good() and nmt.Value.Value == "operational"):
                    return False
                if not fresh.Value.Value:
                    return False
            return True

        await eventually(operational, 20, "both drives operational with fresh heartbeats")
        assert (await read("conveyor", "NodeId")).Value.Value == 2
        assert (await read("gripper", "NodeId")).Value.Value == 3
        age = await read("gripper", "HeartbeatAgeMs")
        assert age.StatusCode.is_good()
        assert age.Value.Value <= drive_cell.settings.canopen_heartbeat_timeout_ms + 1000

        code_node = await drives["gripper"].get_child(f"{vendor}:LastEmcyCode")
        changes = _Changes()
        subscription = await mes.client.create_subscription(50, changes)
        await subscription.subscribe_data_change(code_node)
        await eventually(lambda: _async(bool(changes.values)), 5, "the initial value")
        settings = drive_cell.settings
        mock = MockPlc(settings.mockplc_control, "127.0.0.1", settings.plc_port)
        mock.inject("drive-emcy", drive="gripper", code=0x2310)
        await eventually(lambda: _async(0x2310 in changes.values), 5, "the EMCY's data change")
        text = await read("gripper", "LastEmcyText")
        assert text.Value.Value == "Continuous over-current"
        at = await read("gripper", "LastEmcyTime")
        assert at.Value.Value.year >= 2024
        assert (await read("gripper", "Healthy")).Value.Value is False

        # Read-only for every user, the MES role included.
        with pytest.raises(ua.UaStatusCodeError):
            await code_node.write_value(ua.Variant(0, ua.VariantType.UInt16))


async def _async(value: bool) -> bool:
    await asyncio.sleep(0)
    return value
