"""Hand-made PLC images and an in-memory PLC link for the gateway's unit tests."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

from cell import CellMode, CellStatus, RobotMode, SafetySnapshot, StopCause
from gateways.plc import PlcError, PlcExceptionResponse, PlcLinkError, PlcView
from gateways.plc._registers import (
    ACTIVE_PROGRAM,
    CMD,
    CMD_ACK_SEQ,
    CMD_ENABLED,
    CMD_RESULT,
    CMD_SEQ,
    COMM_WATCHDOG,
    ESTOP_OK,
    GUARD_DOOR_CLOSED,
    GUARD_LOCKED,
    LIGHT_CURTAIN_CLEAR,
    MAP_VERSION,
    MODE_AUTO,
    PLC_HEARTBEAT,
    PLC_STATE,
    POINTS_BY_NAME,
    PROG_REQ,
    PROG_RUNNING,
    PROG_SEL_ACK,
    PROG_SEL_STATUS,
    ROBOT_MODE,
    ROBOT_STATUS,
    SAFE_OUTPUTS_ON,
    SAFETY_PLC_HEARTBEAT,
    SAFETY_PLC_OK,
    SAFETY_STATUS,
    SAFETY_STATUS_INV,
    STATUS_VALID,
    SYS_READY,
    CommandCode,
)

HEALTHY_SAFETY_WORD = (
    ESTOP_OK.mask
    | GUARD_DOOR_CLOSED.mask
    | GUARD_LOCKED.mask
    | LIGHT_CURTAIN_CLEAR.mask
    | SAFETY_PLC_OK.mask
    | SAFE_OUTPUTS_ON.mask
    | MODE_AUTO.mask
    | STATUS_VALID.mask
)


def healthy_image(safety_word: int = HEALTHY_SAFETY_WORD, **registers: int) -> list[int]:
    """A 40-register status image of a healthy, idle, ready cell; keyword args override
    registers by name (SAFETY_STATUS_INV follows `safety_word` unless given)."""
    image = [0] * 40
    image[MAP_VERSION.address] = 0x0100
    image[PLC_STATE.address] = 2
    image[PLC_HEARTBEAT.address] = 100
    image[COMM_WATCHDOG.address] = 1
    image[SAFETY_STATUS.address] = safety_word
    image[SAFETY_STATUS_INV.address] = ~safety_word & 0xFFFF
    image[SAFETY_PLC_HEARTBEAT.address] = 200
    image[ROBOT_MODE.address] = 2
    image[ROBOT_STATUS.address] = CMD_ENABLED.mask | SYS_READY.mask
    for name, value in registers.items():
        image[POINTS_BY_NAME[name].address] = value
    return image


def ok_snapshot(revision: int = 5, mode: CellMode = CellMode.AUTO) -> SafetySnapshot:
    """A safety snapshot that says ok."""
    return SafetySnapshot(
        revision=revision,
        ok=True,
        reasons=(),
        stop_cause=StopCause.NONE,
        mode=mode,
        age_ms=0,
        source="fake",
        taken_at_ns=0,
        event_counter=0,
        link_up=True,
    )


def ready_status(**overrides: object) -> CellStatus:
    """A cell status of an idle robot that accepts remote commands."""
    status = dataclasses.replace(
        CellStatus.unknown(),
        revision=1,
        link_up=True,
        plc_state=2,
        robot_mode=RobotMode.IDLE,
        cmd_enabled=True,
        sys_ready=True,
        comm_watchdog_ok=True,
    )
    return dataclasses.replace(status, **overrides)  # type: ignore[arg-type]


@dataclass
class ViewBox:
    """A mutable holder of the PlcView the executor sees (the poller's role in unit tests)."""

    view: PlcView

    def __call__(self) -> PlcView:
        return self.view


def fresh_view(clock_ns: int, **overrides: object) -> PlcView:
    """A view of a safe, ready cell polled at `clock_ns`."""
    view = PlcView(
        safety=ok_snapshot(), status=ready_status(), degraded_at_revision=0, polled_at_ns=clock_ns
    )
    return dataclasses.replace(view, **overrides)  # type: ignore[arg-type]


@dataclass
class FakePlc:
    """An in-memory register array behind the PlcLink protocol; acks commands like a PLC scan.

    `ack_commands` says which CMD codes get acknowledged at the moment they are written (None:
    all); `plc_result` is the CMD_RESULT given; `fail` makes every request raise that error.
    """

    registers: list[int] = field(default_factory=lambda: [0] * 120)
    is_up: bool = True
    reconnects: int = 0
    ack_commands: set[int] | None = None
    plc_result: int = 0
    echo_program: bool = True
    fail: PlcError | None = None
    write_exception_code: int = 0
    live_heartbeats: bool = True
    # Addresses of life counters that stop moving (a frozen PLC or safety CPU).
    frozen: set[int] = field(default_factory=set)
    writes: list[tuple[int, list[int]]] = field(default_factory=list)
    # How many writes went through the stop lane.
    urgent_writes: int = 0
    reads: int = 0
    # While set, status reads hang until it is cleared (a silent PLC, a blackholed link).
    hang: asyncio.Event | None = None

    def __post_init__(self) -> None:
        self.registers[:40] = healthy_image()

    def _check(self) -> None:
        if self.fail is not None:
            raise self.fail
        if not self.is_up:
            raise PlcLinkError("fake link down")

    async def read_status_block(self) -> tuple[int, ...]:
        self._check()
        if self.hang is not None:
            await self.hang.wait()
            self._check()
        self.reads += 1
        if self.live_heartbeats:
            # Like a PLC that has scanned at least once since the last poll.
            for point in (PLC_HEARTBEAT, SAFETY_PLC_HEARTBEAT):
                if point.address in self.frozen:
                    continue
                self.registers[point.address] = (self.registers[point.address] + 1) & 0xFFFF
        return tuple(self.registers[:40])

    async def read_back(self, address: int, count: int) -> tuple[int, ...]:
        self._check()
        return tuple(self.registers[address : address + count])

    async def write_block(self, address: int, values: Sequence[int]) -> None:
        self._check()
        if self.write_exception_code:
            raise PlcExceptionResponse(
                "fake exception",
                function_code=0x90,
                exception_code=self.write_exception_code,
            )
        values = list(values)
        self.writes.append((address, values))
        old_seq = self.registers[CMD_SEQ.address]
        self.registers[address : address + len(values)] = values
        if self.registers[CMD_SEQ.address] != old_seq:
            self._execute()

    async def write_urgent(self, address: int, values: Sequence[int]) -> None:
        self.urgent_writes += 1
        await self.write_block(address, values)

    @property
    def command_writes(self) -> list[tuple[int, list[int]]]:
        """Every write except SUP_HEARTBEAT."""
        return [(address, values) for address, values in self.writes if address != 100]

    def _execute(self) -> None:
        code = self.registers[CMD.address]
        if self.ack_commands is not None and code not in self.ack_commands:
            return
        self.ack()

    def ack(self) -> None:
        """Process the pending command now (what the next PLC scan would do)."""
        code = self.registers[CMD.address]
        self.registers[CMD_ACK_SEQ.address] = self.registers[CMD_SEQ.address]
        self.registers[CMD_RESULT.address] = self.plc_result
        if self.plc_result:
            return
        if code == CommandCode.SELECT_PROGRAM:
            program = self.registers[PROG_REQ.address] if self.echo_program else 99
            self.registers[PROG_SEL_ACK.address] = program
            self.registers[ACTIVE_PROGRAM.address] = program
            self.registers[PROG_SEL_STATUS.address] = 1
        elif code in (CommandCode.START, CommandCode.RESUME):
            self.registers[ROBOT_MODE.address] = 3
            self.registers[ROBOT_STATUS.address] |= PROG_RUNNING.mask
        elif code == CommandCode.STOP:
            self.registers[ROBOT_MODE.address] = 2
            self.registers[ROBOT_STATUS.address] &= ~PROG_RUNNING.mask
        elif code == CommandCode.HOLD:
            self.registers[ROBOT_MODE.address] = 4
