"""Link faults between the client and the PLC, as a Modbus client experiences them."""

from __future__ import annotations

import asyncio
import time

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusIOException

from mockplc import MockPlc, Reg

from .conftest import UNIT, modbus_client, wait_until


async def read_ok(client: AsyncModbusTcpClient) -> bool:
    reply = await client.read_holding_registers(0, count=40, device_id=UNIT)
    return not reply.isError() and reply.registers[Reg.MAP_VERSION] == 0x0100


async def fresh_client(plc: MockPlc) -> AsyncModbusTcpClient:
    client = modbus_client(*plc.modbus_address)
    assert await client.connect()
    return client


async def test_drop_link_resets_connections_and_refuses_new_ones(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    assert await read_ok(client)
    await mock_plc.inject("drop-link")

    async def reset_seen() -> bool:
        return not client.connected

    await wait_until(reset_seen, timeout_s=1.0, what="the client to see the reset")
    with pytest.raises(ConnectionException):
        await client.read_holding_registers(0, count=1, device_id=UNIT)
    host, port = mock_plc.modbus_address
    with pytest.raises(ConnectionRefusedError):
        await asyncio.open_connection(host, port)
    assert mock_plc.statistics().connections_reset >= 1

    await mock_plc.clear("drop-link")
    again = await fresh_client(mock_plc)
    try:
        assert await read_ok(again)
    finally:
        again.close()


async def test_blackhole_times_out_and_starves_the_plc(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    assert await read_ok(client)
    await mock_plc.inject("blackhole")
    started_s = time.monotonic()
    with pytest.raises(ModbusIOException):
        await client.read_holding_registers(0, count=1, device_id=UNIT)
    assert 0.25 <= time.monotonic() - started_s < 1.0  # the client's own 0.3 s timeout
    with pytest.raises(ModbusIOException):
        await client.write_registers(Reg.SUP_HEARTBEAT, [9], device_id=UNIT)
    assert mock_plc.registers()[Reg.SUP_HEARTBEAT] == 0  # the write never reached the PLC
    assert mock_plc.statistics().bytes_swallowed > 0

    await mock_plc.clear("blackhole")
    again = await fresh_client(mock_plc)
    try:
        assert await read_ok(again)
    finally:
        again.close()


async def test_latency_delays_each_response(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    await mock_plc.inject("latency", latency_ms=150)
    for _ in range(2):
        started_s = time.monotonic()
        assert await read_ok(client)
        assert 0.14 <= time.monotonic() - started_s < 0.3
    await mock_plc.inject("latency", latency_ms=500)  # longer than the client's timeout
    with pytest.raises(ModbusIOException):
        await client.read_holding_registers(0, count=1, device_id=UNIT)
    await mock_plc.clear("latency")
    again = await fresh_client(mock_plc)
    try:
        await wait_until(lambda: read_ok(again), timeout_s=1.0, what="a prompt answer")
    finally:
        again.close()


async def test_truncated_frames_time_out(mock_plc: MockPlc, client: AsyncModbusTcpClient) -> None:
    await mock_plc.inject("truncate", cut_bytes=3)
    with pytest.raises(ModbusIOException):
        await client.read_holding_registers(0, count=10, device_id=UNIT)
    await mock_plc.clear("truncate")
    again = await fresh_client(mock_plc)
    try:
        assert await read_ok(again)
    finally:
        again.close()
