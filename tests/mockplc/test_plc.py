"""Every cell and image fault, injected into a running mock and seen by a Modbus client."""

from __future__ import annotations

import time

import pytest
from pymodbus.client import AsyncModbusTcpClient

from mockplc import (
    Command,
    CommandResult,
    CommandSource,
    FaultError,
    MockPlc,
    MockPlcConfig,
    PartSensor,
    Reg,
    RobotMode,
    RobotStatusBit,
    SafetyBit,
    StopCause,
)

from .conftest import UNIT, Supervisor, wait_until


async def read_status(client: AsyncModbusTcpClient) -> list[int]:
    reply = await client.read_holding_registers(0, count=40, device_id=UNIT)
    assert not reply.isError(), reply
    return list(reply.registers)


async def status_where(client: AsyncModbusTcpClient, what: str, check: object) -> list[int]:
    """Poll registers 0..39 until `check(status)` holds."""
    assert callable(check)

    async def probe() -> list[int] | None:
        status = await read_status(client)
        return status if check(status) else None

    return await wait_until(probe, timeout_s=1.0, what=what)


@pytest.mark.parametrize(
    ("kind", "args", "lost", "cause", "detail"),
    [
        ("estop", {"circuit": 1}, SafetyBit.ESTOP_OK, StopCause.ESTOP, (Reg.ESTOP_CIRCUITS, 0b101)),
        (
            "guard-open",
            {"door": 1},
            SafetyBit.GUARD_DOOR_CLOSED | SafetyBit.GUARD_LOCKED,
            StopCause.GUARD,
            (Reg.GUARD_DOORS, 0b01),
        ),
        ("light-curtain", {}, SafetyBit.LIGHT_CURTAIN_CLEAR, StopCause.LIGHT_CURTAIN, None),
        (
            "safety-plc-fault",
            {"code": 17},
            SafetyBit.SAFETY_PLC_OK,
            StopCause.SAFETY_PLC_FAULT,
            (Reg.SAFETY_FAULT_CODE, 17),
        ),
    ],
)
async def test_safety_fault_aborts_the_running_program(
    mock_plc: MockPlc,
    supervisor: Supervisor,
    kind: str,
    args: dict[str, int],
    lost: SafetyBit,
    cause: StopCause,
    detail: tuple[Reg, int] | None,
) -> None:
    running = await supervisor.select_and_start(1)
    assert (await mock_plc.inject(kind, **args)).ok
    status = await status_where(
        supervisor.client, "safety stop", lambda s: s[Reg.ROBOT_MODE] == RobotMode.SAFETY_STOP
    )
    safety = SafetyBit(status[Reg.SAFETY_STATUS])
    assert safety & lost == 0
    assert SafetyBit.SAFE_OUTPUTS_ON not in safety
    assert SafetyBit.SAFETY_RESET_REQUIRED in safety
    assert status[Reg.STOP_CAUSE] == cause
    assert status[Reg.SAFETY_EVENT_COUNTER] > running[Reg.SAFETY_EVENT_COUNTER]
    assert status[Reg.SAFETY_STATUS_INV] == ~status[Reg.SAFETY_STATUS] & 0xFFFF
    assert status[Reg.ROBOT_STATUS] & RobotStatusBit.PROTECTIVE_STOP
    assert not status[Reg.ROBOT_STATUS] & RobotStatusBit.PROG_RUNNING
    if detail is not None:
        assert status[detail[0]] == detail[1]
    # Whatever the supervisor says, the robot does not start again until the physical reset.
    assert (await supervisor.command(Command.START))[Reg.CMD_RESULT] == (
        CommandResult.SAFETY_NOT_OK
    )
    refused = await mock_plc.inject("safety-reset")
    assert not refused.ok and refused.detail["refused"] is True
    assert (await mock_plc.clear(kind)).detail == {"was_active": True}
    assert (await mock_plc.inject("safety-reset")).ok
    status = await status_where(
        supervisor.client, "idle after reset", lambda s: s[Reg.ROBOT_MODE] == RobotMode.IDLE
    )
    assert status[Reg.ACTIVE_PROGRAM] == 0 and status[Reg.STOP_CAUSE] == StopCause.NONE
    await supervisor.select_and_start(1)


async def test_freeze_heartbeats(mock_plc: MockPlc, client: AsyncModbusTcpClient) -> None:
    await mock_plc.inject("freeze-heartbeat")
    frozen = (await read_status(client))[Reg.PLC_HEARTBEAT]
    first_safety = (await read_status(client))[Reg.SAFETY_PLC_HEARTBEAT]
    await status_where(
        client, "safety heartbeat moving", lambda s: s[Reg.SAFETY_PLC_HEARTBEAT] != first_safety
    )
    assert (await read_status(client))[Reg.PLC_HEARTBEAT] == frozen
    await mock_plc.clear("freeze-heartbeat")
    await status_where(client, "heartbeat moving", lambda s: s[Reg.PLC_HEARTBEAT] != frozen)

    await mock_plc.inject("freeze-safety-heartbeat")
    frozen_safety = (await read_status(client))[Reg.SAFETY_PLC_HEARTBEAT]
    heartbeat = (await read_status(client))[Reg.PLC_HEARTBEAT]
    await status_where(client, "PLC heartbeat moving", lambda s: s[Reg.PLC_HEARTBEAT] != heartbeat)
    assert (await read_status(client))[Reg.SAFETY_PLC_HEARTBEAT] == frozen_safety


@pytest.mark.parametrize(
    ("variant", "corrupt"),
    [
        ("inverse", lambda s: s[Reg.SAFETY_STATUS] ^ s[Reg.SAFETY_STATUS_INV] != 0xFFFF),
        ("invalid", lambda s: not s[Reg.SAFETY_STATUS] & SafetyBit.STATUS_VALID),
        ("version", lambda s: s[Reg.MAP_VERSION] == 0x0200),
    ],
)
async def test_corrupt_image(
    mock_plc: MockPlc, client: AsyncModbusTcpClient, variant: str, corrupt: object
) -> None:
    await mock_plc.inject("corrupt-image", variant=variant)
    await status_where(client, f"corrupt image ({variant})", corrupt)
    await mock_plc.clear("corrupt-image")
    status = await status_where(
        client, "valid image", lambda s: s[Reg.SAFETY_STATUS] & SafetyBit.STATUS_VALID
    )
    await status_where(
        client,
        "sound image",
        lambda s: s[Reg.MAP_VERSION] == 0x0100 and s[Reg.SAFETY_STATUS] ^ s[16] == 0xFFFF,
    )
    assert status[Reg.ROBOT_MODE] == RobotMode.IDLE  # the image was corrupt, not the cell


async def test_modbus_exception_answers_every_request(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    await mock_plc.inject("modbus-exception", code=6)
    read = await client.read_holding_registers(0, count=40, device_id=UNIT)
    assert read.isError() and read.exception_code == 6
    write = await client.write_registers(Reg.SUP_HEARTBEAT, [77], device_id=UNIT)
    assert write.isError() and write.exception_code == 6
    await mock_plc.inject("modbus-exception", code=4)  # replaces the first
    read = await client.read_holding_registers(0, count=1, device_id=UNIT)
    assert read.exception_code == 4
    await mock_plc.clear("modbus-exception")
    requests = await client.read_holding_registers(Reg.SUP_HEARTBEAT, count=1, device_id=UNIT)
    assert requests.registers == [0]  # the refused write never landed


async def test_chatter_part_sensor(mock_plc: MockPlc, client: AsyncModbusTcpClient) -> None:
    await mock_plc.inject("chatter", signal="part-sensor", frequency_hz=25)
    seen: set[int] = set()

    async def both_levels() -> bool:
        seen.add((await read_status(client))[Reg.PART_SENSORS] & PartSensor.INFEED)
        return len(seen) == 2

    await wait_until(both_levels, timeout_s=1.0, what="PART_SENSORS bit 0 toggling")
    assert (await read_status(client))[Reg.ROBOT_MODE] == RobotMode.IDLE


async def test_chatter_door_trips_and_blocks_the_reset(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    await mock_plc.inject("chatter", signal="door", frequency_hz=20)
    seen: set[int] = set()

    async def toggling() -> bool:
        seen.add((await read_status(client))[Reg.GUARD_DOORS])
        return len(seen) == 2

    await wait_until(toggling, timeout_s=1.0, what="guard door 0 toggling")
    status = await read_status(client)
    assert status[Reg.SAFETY_STATUS] & SafetyBit.SAFETY_RESET_REQUIRED
    refused = await mock_plc.inject("safety-reset")
    assert not refused.ok and "door chattering" in refused.error
    await mock_plc.clear("chatter")
    assert (await mock_plc.inject("safety-reset")).ok


async def test_robot_fault_and_fault_reset_over_modbus(
    mock_plc: MockPlc, supervisor: Supervisor
) -> None:
    await supervisor.select_and_start(2)
    await mock_plc.inject("robot-fault", code=42)
    status = await status_where(
        supervisor.client, "robot fault", lambda s: s[Reg.ROBOT_MODE] == RobotMode.FAULT
    )
    assert status[Reg.ROBOT_FAULT_CODE] == 42
    assert status[Reg.ROBOT_STATUS] & RobotStatusBit.FAULT
    assert status[Reg.ACTIVE_PROGRAM] == 0
    assert [f["kind"] for f in mock_plc.active_faults()] == ["robot-fault"]
    reset = await supervisor.command(Command.FAULT_RESET)
    assert reset[Reg.CMD_RESULT] == CommandResult.OK
    assert reset[Reg.ROBOT_MODE] == RobotMode.IDLE and reset[Reg.ROBOT_FAULT_CODE] == 0
    assert mock_plc.active_faults() == []


async def test_mode_selector(mock_plc: MockPlc, supervisor: Supervisor) -> None:
    await mock_plc.inject("mode", mode="t1")
    status = await status_where(
        supervisor.client, "manual mode", lambda s: s[Reg.ROBOT_MODE] == RobotMode.MANUAL
    )
    assert status[Reg.SAFETY_STATUS] & SafetyBit.MODE_T1
    assert not status[Reg.ROBOT_STATUS] & RobotStatusBit.CMD_ENABLED
    selected = await supervisor.command(Command.SELECT_PROGRAM, 1)
    assert selected[Reg.CMD_RESULT] == CommandResult.NOT_ALLOWED
    await mock_plc.inject("mode", mode="auto")
    await status_where(
        supervisor.client, "auto again", lambda s: s[Reg.SAFETY_STATUS] & SafetyBit.MODE_AUTO
    )
    await supervisor.select_and_start(1)


async def test_clear_all_does_not_press_the_reset(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    await mock_plc.inject("estop")
    await mock_plc.inject("latency", latency_ms=5)
    await mock_plc.inject("robot-fault")
    cleared = await mock_plc.clear_all()
    assert sorted(cleared.detail["cleared"]) == ["estop", "latency", "robot-fault"]  # type: ignore[call-overload]
    assert mock_plc.active_faults() == []
    status = await read_status(client)
    assert status[Reg.SAFETY_STATUS] & SafetyBit.SAFETY_RESET_REQUIRED
    assert status[Reg.ROBOT_MODE] == RobotMode.SAFETY_STOP


async def test_bad_injections_raise(mock_plc: MockPlc) -> None:
    with pytest.raises(FaultError, match="unknown fault kind"):
        await mock_plc.inject("earthquake")
    with pytest.raises(FaultError, match="missing argument latency_ms"):
        await mock_plc.inject("latency")
    with pytest.raises(FaultError, match="nothing to clear"):
        await mock_plc.clear("safety-reset")
    with pytest.raises(FaultError, match="nothing to clear"):
        await mock_plc.clear("local-start")
    with pytest.raises(FaultError, match=r"program must be in 1\.\.6"):
        await mock_plc.inject("local-start", program=7)


async def test_status_and_statistics(mock_plc: MockPlc, client: AsyncModbusTcpClient) -> None:
    await read_status(client)
    await client.write_registers(0, [1], device_id=UNIT)
    await mock_plc.inject("estop", circuit=2)
    status = mock_plc.status()
    assert status["faults"] == [
        {"kind": "estop", "args": {"circuit": 2}, "active_for_s": pytest.approx(0, abs=0.5)}
    ]
    registers = status["registers"]
    assert isinstance(registers, dict) and registers["MAP_VERSION"] == 0x0100
    stats = mock_plc.statistics()
    assert stats.scans > 0 and stats.writes_refused == 1 and stats.connections_open == 1


async def test_journal_records_supervisor_commands_on_the_host_clocks(
    mock_plc: MockPlc, supervisor: Supervisor
) -> None:
    monotonic_before, wall_before = time.monotonic_ns(), time.time_ns()
    await supervisor.select_and_start(2)
    await supervisor.command(Command.STOP)
    monotonic_after, wall_after = time.monotonic_ns(), time.time_ns()
    entries = mock_plc.journal()
    assert [(e.index, e.record.command, e.record.seq, e.record.result) for e in entries] == [
        (1, Command.SELECT_PROGRAM, 1, CommandResult.OK),
        (2, Command.START, 2, CommandResult.OK),
        (3, Command.STOP, 3, CommandResult.OK),
    ]
    assert {e.record.source for e in entries} == {CommandSource.SUPERVISOR}
    assert [(e.record.mode_before, e.record.mode_after) for e in entries] == [
        (RobotMode.IDLE, RobotMode.IDLE),
        (RobotMode.IDLE, RobotMode.RUNNING),
        (RobotMode.RUNNING, RobotMode.IDLE),
    ]
    # The same clocks as any process on the host: a supervisor can compare its own stamps.
    stamps = [e.monotonic_ns for e in entries]
    assert monotonic_before <= stamps[0] < stamps[1] < stamps[2] <= monotonic_after
    assert all(wall_before <= e.wall_time_ns <= wall_after for e in entries)
    assert [e.index for e in mock_plc.journal(since=2)] == [3]
    journal = mock_plc.status()["journal"]
    assert isinstance(journal, dict) and journal["total"] == 3
    assert journal["newest"] == [e.to_json() for e in entries]


async def test_local_start_runs_the_cell_without_a_supervisor_command(
    mock_plc: MockPlc, supervisor: Supervisor
) -> None:
    await supervisor.select_and_start(1)
    await supervisor.command(Command.STOP)
    await supervisor.beat()
    before = await supervisor.status()
    request_block = mock_plc.registers()[Reg.SUP_HEARTBEAT : Reg.SPEED_OVERRIDE_PCT + 1]

    reply = await mock_plc.inject("local-start", program=3)
    assert reply.ok and reply.detail == {"program": 3, "index": 4}  # after select, start, stop
    status = await supervisor.status()  # no scan needed: the next read shows it
    assert status[Reg.ROBOT_MODE] == RobotMode.RUNNING and status[Reg.ACTIVE_PROGRAM] == 3
    assert status[Reg.CYCLE_COUNT] == 0
    for reg in (Reg.CMD_ACK_SEQ, Reg.CMD_RESULT, Reg.PROG_SEL_STATUS):
        assert status[reg] == before[reg]
    assert mock_plc.registers()[Reg.SUP_HEARTBEAT : Reg.SPEED_OVERRIDE_PCT + 1] == request_block
    local = mock_plc.journal(since=3)
    assert [(e.record.source, e.record.command, e.record.seq, e.record.program) for e in local] == [
        (CommandSource.LOCAL, Command.START, None, 3)
    ]

    stopped = await supervisor.command(Command.STOP)
    assert stopped[Reg.ROBOT_MODE] == RobotMode.IDLE
    assert stopped[Reg.CMD_ACK_SEQ] == before[Reg.CMD_ACK_SEQ] + 1
    assert mock_plc.journal(since=4)[0].record.mode_before is RobotMode.RUNNING


async def test_local_start_refused_by_an_interlock_is_reported_and_journaled(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    await mock_plc.inject("estop", circuit=2)
    refused = await mock_plc.inject("local-start")
    assert not refused.ok
    assert refused.error == "local start refused: safety not OK: e-stop circuit 2 pressed"
    assert refused.detail == {"refused": True, "result": "SAFETY_NOT_OK", "program": 1, "index": 1}
    assert (await read_status(client))[Reg.ROBOT_MODE] == RobotMode.SAFETY_STOP
    (entry,) = mock_plc.journal()
    assert entry.record.source is CommandSource.LOCAL
    assert entry.record.result is CommandResult.SAFETY_NOT_OK


async def test_journal_keeps_the_newest_entries_stamped_by_the_injected_clocks() -> None:
    config = MockPlcConfig(port=0, journal_capacity=60)
    async with MockPlc(config, monotonic=lambda: 5000.0, wall_clock_ns=lambda: 1234) as plc:
        await plc.inject("robot-fault", code=7)
        for _ in range(62):
            assert (await plc.inject("local-start")).error == "local start refused: robot fault 7"
        assert [e.index for e in plc.journal()] == list(range(3, 63))
        assert {(e.monotonic_ns, e.wall_time_ns) for e in plc.journal()} == {
            (5_000_000_000_000, 1234)
        }
        journal = plc.status()["journal"]
        assert isinstance(journal, dict) and journal["total"] == 62
        assert [e["index"] for e in journal["newest"]] == list(range(13, 63))  # the last 50
