"""The mock over real Modbus TCP on 127.0.0.1: the map, the write rules and the DESIGN handshake."""

from __future__ import annotations

import asyncio
import time

import pytest
from pymodbus.client import AsyncModbusTcpClient

from mockplc import (
    Command,
    CommandResult,
    MockPlc,
    MockPlcConfig,
    ProgSelStatus,
    Reg,
    RobotMode,
    RobotStatusBit,
    SafetyBit,
)

from .conftest import ACK_TIMEOUT_S, UNIT, Supervisor, modbus_client, wait_until

SAFETY_OK = (
    SafetyBit.ESTOP_OK
    | SafetyBit.GUARD_DOOR_CLOSED
    | SafetyBit.GUARD_LOCKED
    | SafetyBit.LIGHT_CURTAIN_CLEAR
    | SafetyBit.SAFETY_PLC_OK
    | SafetyBit.SAFE_OUTPUTS_ON
)


async def test_reads_the_map(client: AsyncModbusTcpClient) -> None:
    status = (await client.read_holding_registers(0, count=40, device_id=UNIT)).registers
    assert status[Reg.MAP_VERSION] == 0x0100
    assert status[Reg.PLC_STATE] == 2
    assert status[Reg.SAFETY_STATUS] & SAFETY_OK == SAFETY_OK
    assert status[Reg.SAFETY_STATUS] & SafetyBit.STATUS_VALID
    assert status[Reg.SAFETY_STATUS] ^ status[Reg.SAFETY_STATUS_INV] == 0xFFFF
    assert status[Reg.ROBOT_MODE] == RobotMode.IDLE
    requests = (await client.read_holding_registers(100, count=5, device_id=UNIT)).registers
    assert requests == [0, 0, 0, 0, 100]
    whole = await client.read_holding_registers(0, count=120, device_id=UNIT)
    assert not whole.isError() and len(whole.registers) == 120
    mirrored = await client.read_input_registers(0, count=40, device_id=UNIT)
    assert mirrored.registers[Reg.MAP_VERSION] == 0x0100
    assert mirrored.registers[Reg.SAFETY_STATUS] == status[Reg.SAFETY_STATUS]


async def test_heartbeat_counts_scans(client: AsyncModbusTcpClient) -> None:
    async def heartbeat() -> int:
        reply = await client.read_holding_registers(Reg.PLC_HEARTBEAT, count=2, device_id=UNIT)
        return int(reply.registers[0])

    began = time.monotonic()
    first = await heartbeat()

    async def advanced() -> bool:
        return (await heartbeat() - first) & 0xFFFF >= 5

    await wait_until(advanced, timeout_s=5.0, what="5 more scans")
    scan_time = await client.read_holding_registers(Reg.PLC_SCAN_TIME_MS, count=1, device_id=UNIT)
    elapsed_ms = (time.monotonic() - began) * 1000
    # The last two scans both ran after the first read, so their distance is at most the time
    # since; and the 10 ms cycle never runs two scans closer than half a period, however busy
    # the host is.
    assert 5 <= scan_time.registers[0] <= elapsed_ms + 1


@pytest.mark.parametrize(
    ("address", "values"),
    [
        (0, [1]),
        (10, [0xFFFF]),
        (39, [0]),
        (38, [0, 0, 0]),  # touches 38..40
        (40, [1]),
        (99, [1, 1]),  # touches 99..100
        (105, [1]),
        (119, [1]),
    ],
)
async def test_writes_outside_100_to_104_get_exception_2(
    client: AsyncModbusTcpClient, address: int, values: list[int]
) -> None:
    before = (await client.read_holding_registers(0, count=40, device_id=UNIT)).registers
    reply = await client.write_registers(address, values, device_id=UNIT)
    assert reply.isError() and reply.exception_code == 2
    single = await client.write_register(address, values[0], device_id=UNIT)
    assert single.isError() and single.exception_code == 2
    after = (await client.read_holding_registers(0, count=40, device_id=UNIT)).registers
    assert after[Reg.SAFETY_STATUS] == before[Reg.SAFETY_STATUS]
    assert after[Reg.MAP_VERSION] == 0x0100


async def test_request_block_is_writable_and_speed_clamped(client: AsyncModbusTcpClient) -> None:
    reply = await client.write_registers(Reg.SPEED_OVERRIDE_PCT, [250], device_id=UNIT)
    assert not reply.isError()

    async def clamped() -> bool:
        read = await client.read_holding_registers(Reg.SPEED_OVERRIDE_PCT, count=1, device_id=UNIT)
        return bool(read.registers == [100])

    await wait_until(clamped, what="speed override clamped to 100")


async def test_other_units_and_bit_functions_are_refused(client: AsyncModbusTcpClient) -> None:
    other = await client.read_holding_registers(0, count=1, device_id=2)
    assert other.isError() and other.exception_code == 0x0B
    coils = await client.read_coils(0, count=8, device_id=UNIT)
    assert coils.isError() and coils.exception_code == 1
    beyond = await client.read_holding_registers(119, count=2, device_id=UNIT)
    assert beyond.isError() and beyond.exception_code == 2


async def test_select_and_start_handshake_as_designed(supervisor: Supervisor) -> None:
    await supervisor.beat()
    status = await supervisor.status()
    robot = RobotStatusBit(status[Reg.ROBOT_STATUS])
    # Preconditions, as DESIGN §4.1 lists them.
    assert RobotStatusBit.CMD_ENABLED in robot and RobotStatusBit.SYS_READY in robot
    assert RobotStatusBit.PROG_RUNNING not in robot
    assert status[Reg.SAFETY_STATUS] & SAFETY_OK == SAFETY_OK
    seq = status[Reg.CMD_ACK_SEQ]
    client = supervisor.client

    started_s = time.monotonic()
    write = await client.write_registers(
        Reg.PROG_REQ, [2, Command.SELECT_PROGRAM, seq + 1], device_id=UNIT
    )
    assert not write.isError()
    back = await client.read_holding_registers(Reg.PROG_REQ, count=3, device_id=UNIT)
    assert back.registers == [2, Command.SELECT_PROGRAM, seq + 1]

    async def acked(expected: int) -> list[int] | None:
        status = await supervisor.status()
        return status if status[Reg.CMD_ACK_SEQ] == expected else None

    selected = await wait_until(lambda: acked(seq + 1), timeout_s=ACK_TIMEOUT_S, what="select")
    assert selected[Reg.CMD_RESULT] == CommandResult.OK
    assert selected[Reg.PROG_SEL_ACK] == 2
    assert selected[Reg.PROG_SEL_STATUS] == ProgSelStatus.ACCEPTED

    await client.write_registers(Reg.CMD, [Command.START, seq + 2], device_id=UNIT)
    back = await client.read_holding_registers(Reg.CMD, count=2, device_id=UNIT)
    assert back.registers == [Command.START, seq + 2]
    started = await wait_until(lambda: acked(seq + 2), timeout_s=ACK_TIMEOUT_S, what="start")
    assert started[Reg.CMD_RESULT] == CommandResult.OK
    assert started[Reg.ROBOT_MODE] == RobotMode.RUNNING
    assert started[Reg.ACTIVE_PROGRAM] == 2
    assert time.monotonic() - started_s < 2 * ACK_TIMEOUT_S


async def test_invalid_program_is_rejected_over_modbus(supervisor: Supervisor) -> None:
    status = await supervisor.command(Command.SELECT_PROGRAM, 42)
    assert status[Reg.CMD_RESULT] == CommandResult.INVALID
    assert status[Reg.PROG_SEL_STATUS] == ProgSelStatus.REJECTED_INVALID


async def test_command_seq_written_alone_is_not_executed(supervisor: Supervisor) -> None:
    await supervisor.command(Command.SELECT_PROGRAM, 1)
    status = await supervisor.status()
    seq = status[Reg.CMD_ACK_SEQ] + 1
    client = supervisor.client
    await client.write_register(Reg.CMD, Command.START, device_id=UNIT)
    await client.write_register(Reg.CMD_SEQ, seq, device_id=UNIT)  # a second request

    async def acked() -> list[int] | None:
        status = await supervisor.status()
        return status if status[Reg.CMD_ACK_SEQ] == seq else None

    status = await wait_until(acked, timeout_s=ACK_TIMEOUT_S, what="ack")
    assert status[Reg.CMD_RESULT] == CommandResult.INVALID
    assert status[Reg.ROBOT_MODE] == RobotMode.IDLE


async def test_supervisor_heartbeat_loss_stops_the_cycle(
    mock_plc: MockPlc, supervisor: Supervisor
) -> None:
    await supervisor.select_and_start(5)

    async def watchdog_dropped() -> list[int] | None:
        status = await supervisor.status()
        return status if status[Reg.COMM_WATCHDOG] == 0 else None

    status = await wait_until(watchdog_dropped, timeout_s=1.5, what="COMM_WATCHDOG drop")
    assert status[Reg.ROBOT_MODE] == RobotMode.IDLE
    assert not status[Reg.ROBOT_STATUS] & RobotStatusBit.PROG_RUNNING
    assert status[Reg.ROBOT_STATUS] & RobotStatusBit.CMD_ENABLED
    assert status[Reg.STOP_CAUSE] == 5


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now_s = 5000.0

    def __call__(self) -> float:
        return self.now_s


async def test_an_injected_clock_drives_cycles_and_watchdog() -> None:
    clock = FakeClock()
    async with MockPlc(MockPlcConfig(port=0, seed=5), monotonic=clock) as plc:
        client = modbus_client(*plc.modbus_address)
        assert await client.connect()
        try:
            supervisor = Supervisor(client)
            await supervisor.select_and_start(3)  # 3 s cycles, no real second needed

            async def tick(dt_s: float) -> list[int]:
                """Beat, move PLC time on, and wait for the scan that sees it."""
                await supervisor.beat()
                before = (await supervisor.status())[Reg.PLC_HEARTBEAT]
                clock.now_s += dt_s

                async def scanned() -> list[int] | None:
                    status = await supervisor.status()
                    return status if status[Reg.PLC_HEARTBEAT] != before else None

                return await wait_until(scanned, what="a scan")

            for _ in range(12):
                status = await tick(0.25)  # binary-exact steps: exactly 3 s of PLC time
            assert status[Reg.CYCLE_COUNT] == 1
            assert status[Reg.CYCLE_TIME_MS] == 3000
            assert status[Reg.PARTS_GOOD] + status[Reg.PARTS_BAD] == 1
            assert status[Reg.PLC_UPTIME_S + 1] == 3

            clock.now_s += 0.6  # no supervisor heartbeat for 600 ms of PLC time

            async def stopped() -> list[int] | None:
                status = await supervisor.status()
                return status if status[Reg.COMM_WATCHDOG] == 0 else None

            status = await wait_until(stopped, what="COMM_WATCHDOG drop on the fake clock")
            assert status[Reg.ROBOT_MODE] == RobotMode.IDLE
        finally:
            client.close()


async def test_clean_shutdown_frees_the_port(mock_plc: MockPlc) -> None:
    host, port = mock_plc.modbus_address
    await mock_plc.aclose()
    await mock_plc.aclose()  # twice is fine
    with pytest.raises(OSError):
        await asyncio.open_connection(host, port)
