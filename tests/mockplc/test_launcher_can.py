"""`cell run --sim` starts the mock with its CAN bus, and run.json says where it answers."""

from __future__ import annotations

import json
import sys

import canopen
import pytest

from cell._config import Settings
from cell._launcher_mockplc import mock_plc_argv, mock_plc_ports
from mockplc import EDS_PATH
from tests.conftest import RunningCell

pytestmark = pytest.mark.timeout(120)


def test_the_mock_is_started_with_the_can_port_and_the_bus_name() -> None:
    settings = Settings(sim=True, mockplc_can_port=30123, canopen_channel="cellbus")
    argv = mock_plc_argv(settings, sys.executable)
    assert argv[argv.index("--can-port") + 1] == "30123"
    assert argv[argv.index("--can-bus") + 1] == "cellbus"
    assert 30123 in mock_plc_ports(settings)  # the launcher waits for it to open


def test_a_canopen_master_reaches_the_drives_where_run_json_says(
    running_cell: RunningCell,
) -> None:
    run = json.loads((running_cell.settings.state_path / "run.json").read_text())
    can = run["endpoints"]["can"]
    assert can == {
        "interface": "socketcand",
        "host": "127.0.0.1",
        "port": running_cell.settings.mockplc_can_port,
        "channel": "can0",
    }
    network = canopen.Network()
    network.connect(
        interface=can["interface"], channel=can["channel"], host=can["host"], port=can["port"]
    )
    try:
        for node_id, name in ((2, "SIM-CONVEYOR"), (3, "SIM-GRIPPER")):
            node = canopen.RemoteNode(node_id, canopen.import_od(str(EDS_PATH), node_id))
            network.add_node(node)
            node.sdo.MAX_RETRIES = 1
            assert node.sdo[0x1000].raw == 0x00020192
            assert node.sdo[0x1008].raw == name
    finally:
        network.disconnect()
