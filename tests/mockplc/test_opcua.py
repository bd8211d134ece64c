"""The mock's OPC UA face, with a real asyncua client on 127.0.0.1: the same memory as Modbus,
the same write rules, the same handshake and the same link faults."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from asyncua import Client, ua
from pymodbus.client import AsyncModbusTcpClient

from mockplc import Command, CommandResult, MockPlc, MockPlcConfig, Reg
from mockplc._opcua import NAMESPACE_URI, OPCUA_VARIABLES
from tests.mockplc.conftest import UNIT, modbus_client, wait_until

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
async def dual_plc(control_path: Path) -> AsyncIterator[MockPlc]:
    """A mock serving both Modbus and OPC UA on free ports."""
    config = MockPlcConfig(port=0, opcua_port=0, control_path=control_path, seed=3)
    async with MockPlc(config) as plc:
        yield plc


@pytest.fixture
async def opcua(dual_plc: MockPlc) -> AsyncIterator[tuple[Client, int]]:
    """A connected asyncua client and the mock's namespace index."""
    assert dual_plc.opcua_endpoint is not None
    client = Client(dual_plc.opcua_endpoint, timeout=2)
    await client.connect()
    try:
        yield client, await client.get_namespace_index(NAMESPACE_URI)
    finally:
        await client.disconnect()


async def _status(client: Client, ns: int) -> list[int]:
    return list(await client.get_node(ua.NodeId("Status", ns)).read_value())


async def _write(client: Client, ns: int, values: dict[str, int]) -> list[ua.StatusCode]:
    nodes = [
        ua.WriteValue(
            NodeId=ua.NodeId(name, ns),
            AttributeId=ua.AttributeIds.Value,
            Value=ua.DataValue(ua.Variant(value, ua.VariantType.UInt16)),
        )
        for name, value in values.items()
    ]
    return await client.uaclient.write(ua.WriteParameters(NodesToWrite=nodes))


async def test_every_point_is_a_variable_and_the_status_array_is_the_modbus_block(
    dual_plc: MockPlc, opcua: tuple[Client, int]
) -> None:
    client, ns = opcua
    names = {v.name for v in OPCUA_VARIABLES}
    assert {"Status", "SAFETY_STATUS", "CMD_SEQ", "PLC_UPTIME_S"} <= names
    plc = await client.nodes.objects.get_child(f"{ns}:MockPLC")
    children = {(await node.read_browse_name()).Name for node in await plc.get_children()}
    assert children == names
    modbus = modbus_client(*dual_plc.modbus_address)
    assert await modbus.connect()
    try:
        await dual_plc.inject("freeze-heartbeat")
        await dual_plc.inject("freeze-safety-heartbeat")
        # With the counters frozen only the scan time moves; compare the rest of the block.
        reply = await modbus.read_holding_registers(0, count=40, device_id=UNIT)
        over_opcua = await _status(client, ns)
        moving = {Reg.PLC_SCAN_TIME_MS, Reg.PLC_UPTIME_S, Reg.PLC_UPTIME_S + 1}
        assert len(over_opcua) == 40
        assert [v for i, v in enumerate(over_opcua) if i not in moving] == [
            v for i, v in enumerate(reply.registers) if i not in moving
        ]
        safety = await client.get_node(ua.NodeId("SAFETY_STATUS", ns)).read_value()
        assert safety == over_opcua[Reg.SAFETY_STATUS]
    finally:
        modbus.close()


async def test_status_registers_are_read_only_and_a_refused_write_writes_nothing(
    dual_plc: MockPlc, opcua: tuple[Client, int]
) -> None:
    client, ns = opcua
    refused_before = dual_plc.statistics().writes_refused
    codes = await _write(client, ns, {"SAFETY_STATUS": 0xFFFF})
    assert codes[0].value == ua.StatusCodes.BadNotWritable
    status = client.get_node(ua.NodeId("Status", ns))
    assert (await status.read_attribute(ua.AttributeIds.AccessLevel)).Value.Value & 2 == 0
    # A request mixing a writable and a read-only register is refused whole.
    codes = await _write(client, ns, {"PROG_REQ": 7, "CMD_ACK_SEQ": 1})
    assert [c.value for c in codes] == [
        ua.StatusCodes.BadNothingToDo,
        ua.StatusCodes.BadNotWritable,
    ]
    assert dual_plc.registers()[Reg.PROG_REQ] == 0
    assert dual_plc.statistics().writes_refused == refused_before + 2
    codes = await _write(client, ns, {"SUP_HEARTBEAT": 4321})
    assert codes[0].is_good()
    # The same memory: Modbus reads what OPC UA wrote.
    assert dual_plc.registers()[Reg.SUP_HEARTBEAT] == 4321
    assert await client.get_node(ua.NodeId("SUP_HEARTBEAT", ns)).read_value() == 4321


async def test_the_select_handshake_runs_over_opcua(
    dual_plc: MockPlc, opcua: tuple[Client, int]
) -> None:
    client, ns = opcua

    async def heartbeat_and_status() -> list[int] | None:
        await _write(client, ns, {"SUP_HEARTBEAT": (dual_plc.statistics().scans % 60000) + 1})
        status = await _status(client, ns)
        return status if status[Reg.ROBOT_STATUS] & 0b11 == 0b11 else None

    status = await wait_until(heartbeat_and_status, timeout_s=3.0, what="robot ready")
    seq = (status[Reg.CMD_ACK_SEQ] + 1) & 0xFFFF
    codes = await _write(
        client, ns, {"PROG_REQ": 2, "CMD": int(Command.SELECT_PROGRAM), "CMD_SEQ": seq}
    )
    assert all(code.is_good() for code in codes)

    async def acked() -> list[int] | None:
        status = await _status(client, ns)
        return status if status[Reg.CMD_ACK_SEQ] == seq else None

    status = await wait_until(acked, timeout_s=1.0, what="select acknowledged")
    assert status[Reg.CMD_RESULT] == CommandResult.OK
    assert status[Reg.PROG_SEL_ACK] == 2
    # Modbus sees the same: one memory.
    modbus = modbus_client(*dual_plc.modbus_address)
    assert await modbus.connect()
    try:
        reply = await modbus.read_holding_registers(Reg.PROG_SEL_ACK, count=1, device_id=UNIT)
        assert reply.registers == [2]
    finally:
        modbus.close()


async def test_a_subscription_sees_every_scan_and_drop_link_cuts_both_faces(
    dual_plc: MockPlc, opcua: tuple[Client, int]
) -> None:
    client, ns = opcua
    seen: list[int] = []

    class Handler:
        def datachange_notification(self, node: object, value: list[int], data: object) -> None:
            seen.append(value[Reg.PLC_HEARTBEAT])

    subscription = await client.create_subscription(10, Handler())
    await subscription.subscribe_data_change(client.get_node(ua.NodeId("Status", ns)))

    async def several() -> bool:
        return len(set(seen)) >= 10

    await wait_until(several, timeout_s=2.0, what="heartbeat changes over the subscription")
    await dual_plc.inject("drop-link")
    assert dual_plc.opcua_address is not None
    refused = Client(dual_plc.opcua_endpoint or "", timeout=1)
    with pytest.raises((OSError, TimeoutError)):
        await refused.connect()
    modbus: AsyncModbusTcpClient = modbus_client(*dual_plc.modbus_address)
    assert not await modbus.connect()
    modbus.close()
    await dual_plc.clear("drop-link")
    fresh = Client(dual_plc.opcua_endpoint or "", timeout=2)
    await fresh.connect()
    assert len(await _status(fresh, ns)) == 40
    await fresh.disconnect()
