"""CommandExecutor against an in-memory PLC: frame checks, the handshake, stops, the audit."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Awaitable
from typing import Any, TypeVar

import pytest

from cell import (
    Actor,
    AuditEntryDraft,
    CellMode,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    FakeClock,
    RobotMode,
    SafetyReason,
)
from gateways.plc import CommandExecutor, PlcExceptionResponse, next_cmd_seq
from gateways.plc._registers import CMD_ACK_SEQ, CMD_SEQ, ROBOT_MODE
from gateways.plc._stops import STOP_RETRY_DELAYS_S
from tests.gateways.plc.plc_fakes import FakePlc, ViewBox, fresh_view, ok_snapshot, ready_status

T = TypeVar("T")
SECOND = 1_000_000_000
APPROVER = Actor(service="cell.approval", person="alice", terminal="hmi-1")


class Ledger:
    """An audit writer that keeps entries in a list; seq = position + 1."""

    def __init__(self) -> None:
        self.entries: list[AuditEntryDraft] = []
        self.fail = False

    async def __call__(self, entry: AuditEntryDraft) -> int:
        if self.fail:
            raise ConnectionError("ledger unavailable")
        self.entries.append(entry)
        return len(self.entries)

    @property
    def results(self) -> list[tuple[str, str]]:
        return [(entry.action, entry.result) for entry in self.entries]


@dataclasses.dataclass
class Rig:
    clock: FakeClock
    plc: FakePlc
    view: ViewBox
    ledger: Ledger
    executor: CommandExecutor
    seq: int = 0

    def frame(self, **overrides: Any) -> CommandFrame:
        """A valid frame: next seq, issued now, 1 s deadline, current mode and revision."""
        self.seq += 1
        now = self.clock.monotonic_ns()
        frame = CommandFrame(
            seq=self.seq,
            issued_ns=now,
            deadline_ns=now + SECOND,
            mode=CellMode.AUTO,
            source=APPROVER,
            approval_id="appr-1",
            safety_revision=self.view.view.safety.revision,
        )
        return dataclasses.replace(frame, **overrides)

    async def drive(self, coro: Awaitable[T], step_s: float = 0.005) -> T:
        """Run `coro`, moving the fake clock forward until it finishes."""
        task = asyncio.ensure_future(coro)
        for _ in range(2000):
            await asyncio.sleep(0)
            if task.done():
                return task.result()
            await self.clock.advance(step_s)
        task.cancel()
        raise AssertionError("command did not finish within 10 s of fake time")


@pytest.fixture
def rig() -> Rig:
    clock = FakeClock(monotonic_ns=100 * SECOND)
    plc = FakePlc()
    view = ViewBox(fresh_view(clock.monotonic_ns()))
    ledger = Ledger()
    return Rig(clock, plc, view, ledger, CommandExecutor(plc, clock, view, ledger))


async def test_select_program_runs_the_handshake_in_one_write(rig: Rig) -> None:
    result = await rig.executor.execute(CommandKind.SELECT_PROGRAM, rig.frame(), program=2)
    assert result.outcome is CommandOutcome.ACCEPTED, result.detail
    assert rig.plc.command_writes == [(101, [2, 7, 1])]
    assert rig.ledger.results == [
        ("cell.command.select_program", "dispatched"),
        ("cell.command.select_program", "accepted"),
    ]
    assert result.ledger_seq == 2
    entry = rig.ledger.entries[-1]
    assert entry.person == "alice"
    assert entry.approval_id == "appr-1"
    assert entry.safety_revision == 5
    assert entry.cell_mode == "auto"
    assert entry.parameters["program"] == 2
    assert entry.parameters["cmd_seq"] == 1
    assert entry.parameters["frame_seq"] == 1
    assert entry.parameters["detail"] == result.detail


async def test_start_carries_the_speed_override_and_waits_for_running(rig: Rig) -> None:
    await rig.executor.execute(CommandKind.SELECT_PROGRAM, rig.frame(), program=2)
    result = await rig.executor.execute(CommandKind.START, rig.frame(speed_override_pct=60))
    assert result.accepted, result.detail
    assert rig.plc.command_writes[-1] == (102, [1, 2, 60])
    assert rig.plc.registers[ROBOT_MODE.address] == 3


async def test_cmd_seq_continues_from_the_plc_not_from_zero(rig: Rig) -> None:
    """A restarted gateway must never write a CMD_SEQ the PLC already holds."""
    rig.plc.registers[CMD_SEQ.address] = 41
    rig.plc.registers[CMD_ACK_SEQ.address] = 41
    result = await rig.executor.execute(CommandKind.HOME, rig.frame())
    assert result.accepted
    assert rig.plc.command_writes == [(102, [6, 42, 100])]


def test_next_cmd_seq_wraps_and_never_matches_an_old_ack() -> None:
    assert next_cmd_seq(0xFFFF, 0xFFFF) == 0
    assert next_cmd_seq(4, 5) == 6


@pytest.mark.parametrize(
    ("kind", "code"),
    [
        (CommandKind.HOLD, [3, 1]),
        (CommandKind.RESUME, [4, 1, 100]),
        (CommandKind.FAULT_RESET, [5, 1]),
        (CommandKind.HOME, [6, 1, 100]),
    ],
)
async def test_other_commands(rig: Rig, kind: CommandKind, code: list[int]) -> None:
    result = await rig.executor.execute(kind, rig.frame())
    assert result.accepted, result.detail
    assert rig.plc.command_writes == [(102, code)]


async def test_late_frame(rig: Rig) -> None:
    frame = rig.frame()
    await rig.clock.advance(1.5)
    rig.view.view = fresh_view(rig.clock.monotonic_ns())
    result = await rig.executor.execute(CommandKind.START, frame)
    assert result.outcome is CommandOutcome.REJECTED_LATE
    assert "deadline passed" in result.detail
    assert rig.plc.command_writes == []
    assert rig.ledger.results == [("cell.command.start", "rejected_late")]
    assert result.ledger_seq == 1


async def test_frame_from_the_future(rig: Rig) -> None:
    frame = rig.frame(issued_ns=rig.clock.monotonic_ns() + SECOND // 10)
    result = await rig.executor.execute(CommandKind.START, frame)
    assert result.outcome is CommandOutcome.REJECTED_LATE
    assert "future" in result.detail
    assert rig.plc.command_writes == []


async def test_replayed_frame_per_source(rig: Rig) -> None:
    first = rig.frame(seq=5)
    assert (await rig.executor.execute(CommandKind.HOLD, first)).accepted
    again = await rig.executor.execute(CommandKind.HOLD, first)
    older = await rig.executor.execute(CommandKind.HOLD, dataclasses.replace(first, seq=3))
    assert again.outcome is CommandOutcome.REJECTED_REPLAYED
    assert older.outcome is CommandOutcome.REJECTED_REPLAYED
    assert "not above the last seen (5)" in older.detail
    other_source = dataclasses.replace(first, seq=1, source=Actor("jobs", "bob"))
    assert (await rig.executor.execute(CommandKind.HOLD, other_source)).accepted
    assert len(rig.plc.command_writes) == 2
    assert [result for _, result in rig.ledger.results].count("rejected_replayed") == 2


async def test_stale_safety_after_a_degradation(rig: Rig) -> None:
    # Safety went not ok at revision 7 and is ok again at 8: a decision made on 6 is stale.
    rig.view.view = fresh_view(
        rig.clock.monotonic_ns(), safety=ok_snapshot(revision=8), degraded_at_revision=7
    )
    stale = await rig.executor.execute(CommandKind.HOLD, rig.frame(safety_revision=6))
    assert stale.outcome is CommandOutcome.REJECTED_STALE_SAFETY
    assert "degraded at revision 7" in stale.detail
    fresh = await rig.executor.execute(CommandKind.HOLD, rig.frame(safety_revision=8))
    assert fresh.accepted
    assert len(rig.plc.command_writes) == 1


async def test_a_revision_this_gateway_never_published_is_stale(rig: Rig) -> None:
    result = await rig.executor.execute(CommandKind.START, rig.frame(safety_revision=900))
    assert result.outcome is CommandOutcome.REJECTED_STALE_SAFETY
    assert rig.plc.command_writes == []


async def test_wrong_mode(rig: Rig) -> None:
    result = await rig.executor.execute(CommandKind.START, rig.frame(mode=CellMode.T1))
    assert result.outcome is CommandOutcome.REJECTED_WRONG_MODE
    assert "expects mode t1" in result.detail
    assert rig.plc.command_writes == []


async def test_unsafe_now(rig: Rig) -> None:
    unsafe = dataclasses.replace(
        ok_snapshot(), ok=False, reasons=(SafetyReason.ESTOP, SafetyReason.SAFE_OUTPUTS_OFF)
    )
    rig.view.view = fresh_view(rig.clock.monotonic_ns(), safety=unsafe)
    result = await rig.executor.execute(CommandKind.START, rig.frame())
    assert result.outcome is CommandOutcome.REJECTED_UNSAFE
    assert "Emergency stop pressed" in result.detail
    assert rig.plc.command_writes == []
    assert rig.ledger.results == [("cell.command.start", "rejected_unsafe")]


async def test_old_safety_data_is_unsafe(rig: Rig) -> None:
    await rig.clock.advance(0.5)  # the poller has not produced a view for 500 ms
    result = await rig.executor.execute(CommandKind.START, rig.frame())
    assert result.outcome is CommandOutcome.REJECTED_UNSAFE
    assert "500 ms old" in result.detail


async def test_stop_is_allowed_while_unsafe(rig: Rig) -> None:
    unsafe = dataclasses.replace(ok_snapshot(), ok=False, reasons=(SafetyReason.ESTOP,))
    rig.view.view = fresh_view(rig.clock.monotonic_ns(), safety=unsafe)
    result = await rig.executor.execute(CommandKind.STOP, rig.frame(mode=CellMode.T1))
    assert result.accepted, result.detail
    assert rig.plc.command_writes == [(102, [2, 1])]
    # On record alongside the write (never before it), then with its outcome.
    assert rig.ledger.results == [
        ("cell.command.stop", "sending"),
        ("cell.command.stop", "accepted"),
    ]
    assert rig.ledger.entries[0].parameters["cmd_seq"] == 1


@pytest.mark.parametrize(
    ("status", "missing"),
    [
        (ready_status(cmd_enabled=False), "remote commands not enabled"),
        (ready_status(sys_ready=False), "robot system not ready"),
        (ready_status(robot_mode=RobotMode.RUNNING, program_running=True), "robot is running"),
    ],
)
async def test_robot_not_ready(rig: Rig, status: Any, missing: str) -> None:
    rig.view.view = fresh_view(rig.clock.monotonic_ns(), status=status)
    result = await rig.executor.execute(CommandKind.SELECT_PROGRAM, rig.frame(), program=2)
    assert result.outcome is CommandOutcome.REJECTED_NOT_READY
    assert missing in result.detail
    assert rig.plc.command_writes == []


async def test_link_down(rig: Rig) -> None:
    rig.plc.is_up = False
    result = await rig.executor.execute(CommandKind.HOLD, rig.frame())
    assert result.outcome is CommandOutcome.LINK_DOWN
    stop = await rig.executor.stop(APPROVER, "operator")
    assert stop.outcome is CommandOutcome.LINK_DOWN
    assert rig.plc.writes == []


async def test_a_failing_status_read_is_reported_as_link_down_with_its_code(rig: Rig) -> None:
    down = dataclasses.replace(
        ok_snapshot(), ok=False, link_up=False, reasons=(SafetyReason.LINK_DOWN,)
    )
    rig.view.view = fresh_view(
        rig.clock.monotonic_ns(),
        safety=down,
        read_failure="the PLC answered with Modbus exception 4",
        read_exception_code=4,
    )
    result = await rig.executor.execute(CommandKind.START, rig.frame())
    assert result.outcome is CommandOutcome.LINK_DOWN
    assert result.modbus_exception_code == 4


@pytest.mark.parametrize(
    ("frame_change", "program", "kind"),
    [
        ({"seq": 0}, None, CommandKind.START),
        ({}, None, CommandKind.SELECT_PROGRAM),
        ({}, 3, CommandKind.START),
        ({"speed_override_pct": 150}, None, CommandKind.START),
        ({"source": Actor("")}, None, CommandKind.START),
    ],
    ids=["zero-seq", "select-without-program", "program-on-start", "speed-150", "no-source"],
)
async def test_malformed_frames_are_invalid(
    rig: Rig, frame_change: dict[str, Any], program: int | None, kind: CommandKind
) -> None:
    result = await rig.executor.execute(kind, rig.frame(**frame_change), program=program)
    assert result.outcome is CommandOutcome.INVALID
    assert rig.plc.command_writes == []


async def test_refused_by_the_plc(rig: Rig) -> None:
    rig.plc.plc_result = 2
    result = await rig.executor.execute(CommandKind.START, rig.frame())
    assert result.outcome is CommandOutcome.REFUSED_BY_PLC
    assert result.plc_result == 2
    assert "safety not ok" in result.detail


async def test_selection_echo_must_match(rig: Rig) -> None:
    rig.plc.echo_program = False
    result = await rig.executor.execute(CommandKind.SELECT_PROGRAM, rig.frame(), program=2)
    assert result.outcome is CommandOutcome.REFUSED_BY_PLC
    assert "echoes program 99" in result.detail


async def test_ack_timeout(rig: Rig) -> None:
    rig.plc.ack_commands = set()
    started_ns = rig.clock.monotonic_ns()
    result = await rig.drive(rig.executor.execute(CommandKind.HOLD, rig.frame()))
    assert result.outcome is CommandOutcome.ACK_TIMEOUT
    waited_ms = (rig.clock.monotonic_ns() - started_ns) / 1e6
    assert 500 <= waited_ms <= 520
    assert len(rig.plc.command_writes) == 1  # written once, never retried


async def test_modbus_exception_on_the_write(rig: Rig) -> None:
    rig.plc.write_exception_code = 2
    result = await rig.executor.execute(CommandKind.START, rig.frame())
    assert result.outcome is CommandOutcome.REFUSED_BY_PLC
    assert result.modbus_exception_code == 2
    assert "illegal data address" in result.detail


async def test_modbus_exception_before_the_write(rig: Rig) -> None:
    rig.plc.fail = PlcExceptionResponse("x", function_code=0x83, exception_code=4)
    started_ns = rig.clock.monotonic_ns()
    result = await rig.drive(rig.executor.stop(APPROVER, "operator"))
    assert result.outcome is CommandOutcome.REFUSED_BY_PLC
    assert result.modbus_exception_code == 4
    # Tried again for the whole back-off (2.67 s), then given up and reported.
    waited_s = (rig.clock.monotonic_ns() - started_ns) / SECOND
    assert sum(STOP_RETRY_DELAYS_S) <= waited_s <= sum(STOP_RETRY_DELAYS_S) + 0.1
    assert rig.plc.command_writes == []


async def test_a_stop_the_plc_refuses_is_written_again_until_it_takes_it(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    rig.plc.write_exception_code = 6  # server device busy: nothing of the write applied
    stopping = asyncio.ensure_future(rig.executor.stop(APPROVER, "operator"))
    for _ in range(400):  # three refused writes, then the PLC answers again
        await asyncio.sleep(0)
        if rig.plc.urgent_writes >= 3:
            break
        await rig.clock.advance(0.005)
    assert rig.plc.urgent_writes == 3 and rig.plc.command_writes == []
    rig.plc.write_exception_code = 0
    result = await rig.drive(stopping)
    assert result.accepted, result.detail
    assert len(rig.plc.command_writes) == 1  # one stop reached the PLC
    assert rig.plc.command_writes[0][1][0] == 2  # CMD STOP
    assert [e.result for e in rig.ledger.entries] == ["sending"] * 4 + ["accepted"]
    messages = [r.getMessage() for r in caplog.records]
    assert any("writing it again" in m for m in messages)
    assert any("written after the PLC refused it 3 times" in m for m in messages)


async def test_a_refused_command_other_than_stop_is_not_written_again(rig: Rig) -> None:
    rig.plc.write_exception_code = 6
    result = await rig.drive(rig.executor.execute(CommandKind.HOLD, rig.frame()))
    assert result.outcome is CommandOutcome.REFUSED_BY_PLC
    rig.plc.write_exception_code = 0
    await rig.clock.advance(5)
    assert rig.plc.command_writes == []


async def test_no_audit_record_no_command(rig: Rig) -> None:
    rig.ledger.fail = True
    result = await rig.executor.execute(CommandKind.START, rig.frame())
    assert not result.accepted
    assert "audit ledger could not record" in result.detail
    assert rig.plc.command_writes == []
    assert rig.executor.statistics().audit_failures == 1


async def test_a_stop_runs_even_without_the_ledger(rig: Rig) -> None:
    rig.ledger.fail = True
    result = await rig.executor.stop(APPROVER, "operator")
    assert result.accepted
    assert "audit record of this outcome failed" in result.detail
    assert rig.plc.command_writes == [(102, [2, 1])]


async def test_stopping_an_idle_robot_is_accepted_as_already_stopped(rig: Rig) -> None:
    first = await rig.executor.stop(Actor("web", "carol"), "end of shift")
    second = await rig.executor.stop(Actor("web", "carol"), "end of shift")
    assert first.accepted and second.accepted
    assert "already stopped" in first.detail
    assert (
        rig.ledger.results
        == [("cell.command.stop", "sending"), ("cell.command.stop", "accepted")] * 2
    )
    entry = rig.ledger.entries[1]
    assert entry.person == "carol"
    assert entry.parameters["reason"] == "end of shift"
    assert first.ledger_seq == 2 and second.ledger_seq == 4


async def test_stopping_a_running_robot(rig: Rig) -> None:
    rig.plc.registers[ROBOT_MODE.address] = 3
    result = await rig.executor.stop(APPROVER, "operator")
    assert result.accepted
    assert result.detail == "The robot stopped."


async def test_one_command_in_flight_a_second_is_refused_not_queued(rig: Rig) -> None:
    rig.plc.ack_commands = set()
    first = asyncio.ensure_future(rig.executor.execute(CommandKind.HOLD, rig.frame()))
    await asyncio.sleep(0)
    await rig.clock.advance(0.01)
    second = await rig.executor.execute(CommandKind.HOME, rig.frame())
    assert second.outcome is CommandOutcome.REJECTED_NOT_READY
    assert "still in flight" in second.detail
    await rig.drive(first)
    assert len(rig.plc.command_writes) == 1


async def test_stop_pre_empts_a_command_waiting_for_its_ack(rig: Rig) -> None:
    rig.plc.ack_commands = {2}  # the PLC is slow with START but stops at once
    start = asyncio.ensure_future(rig.executor.execute(CommandKind.START, rig.frame()))
    await asyncio.sleep(0)
    await rig.clock.advance(0.02)
    assert not start.done()
    stop_started_ns = rig.clock.monotonic_ns()
    stop = await rig.executor.stop(APPROVER, "operator")
    assert stop.accepted
    assert rig.clock.monotonic_ns() == stop_started_ns  # the stop did not wait at all
    result = await rig.drive(start)
    assert result.outcome is CommandOutcome.ACK_TIMEOUT
    assert "A stop overtook start" in result.detail
    assert [values[0] for _, values in rig.plc.command_writes] == [1, 2]


async def test_a_stop_during_the_ledger_call_keeps_the_command_from_being_written(
    rig: Rig,
) -> None:
    gate = asyncio.Event()
    real_record = rig.ledger.__call__

    async def slow_record(entry: AuditEntryDraft) -> int:
        if entry.result == "dispatched":
            await gate.wait()
        return await real_record(entry)

    executor = CommandExecutor(rig.plc, rig.clock, rig.view, slow_record)
    start = asyncio.ensure_future(executor.execute(CommandKind.START, rig.frame()))
    await asyncio.sleep(0)
    assert (await executor.stop(APPROVER, "operator")).accepted
    gate.set()
    result = await start
    assert result.outcome is CommandOutcome.REJECTED_NOT_READY
    assert "stop was requested" in result.detail
    assert [values[0] for _, values in rig.plc.command_writes] == [2]


async def test_statistics(rig: Rig) -> None:
    await rig.executor.execute(CommandKind.HOLD, rig.frame())
    await rig.executor.execute(CommandKind.START, rig.frame(mode=CellMode.T2))
    stats = rig.executor.statistics()
    assert (stats.commands, stats.accepted, stats.rejected) == (2, 1, 1)
    assert stats.last_cmd_seq == 1 and stats.in_flight == ""


async def test_a_late_stop_frame_with_a_reused_seq_is_still_executed(rig: Rig) -> None:
    assert (await rig.executor.execute(CommandKind.HOME, rig.frame(seq=7))).accepted
    unsafe = dataclasses.replace(ok_snapshot(), ok=False, reasons=(SafetyReason.ESTOP,))
    rig.view.view = fresh_view(rig.clock.monotonic_ns(), safety=unsafe)
    now = rig.clock.monotonic_ns()
    stale = rig.frame(seq=3, issued_ns=now - 5 * SECOND, deadline_ns=now - 4 * SECOND)
    result = await rig.executor.execute(CommandKind.STOP, stale)
    assert result.accepted, result.detail
    assert rig.plc.command_writes[-1] == (102, [2, 2])
    entry = rig.ledger.entries[-1]
    assert (entry.action, entry.result) == ("cell.command.stop", "accepted")
    # What the frame checks would have said is on record; it withheld nothing.
    assert entry.parameters["frame_late_ms"] == 4000.0
    assert entry.parameters["frame_seq_reused"] is True


async def test_a_known_cmd_seq_lets_a_stop_go_out_while_a_poll_hangs(rig: Rig) -> None:
    assert await rig.executor.learn_cmd_seq()
    rig.plc.registers[ROBOT_MODE.address] = 3
    rig.plc.hang = asyncio.Event()  # every status read now waits on a silent PLC
    stop = asyncio.ensure_future(rig.executor.stop(APPROVER, "operator"))
    await asyncio.sleep(0)
    # Written at once, on the stop lane, with no read of CMD_SEQ first.
    assert rig.plc.command_writes == [(102, [2, 1])]
    assert rig.plc.urgent_writes == 1
    assert not stop.done()
    rig.plc.hang.set()
    assert (await rig.drive(stop)).accepted


async def test_two_stops_racing_are_one_stop_with_one_outcome(rig: Rig) -> None:
    rig.plc.registers[ROBOT_MODE.address] = 3
    rig.plc.ack_commands = set()  # the PLC takes its time to scan the stop
    first = asyncio.ensure_future(rig.executor.stop(APPROVER, "operator"))
    await asyncio.sleep(0)
    second = asyncio.ensure_future(rig.executor.stop(Actor("jobs"), "job stopped"))
    await rig.clock.advance(0.02)
    rig.plc.ack()
    results = [await rig.drive(first), await rig.drive(second)]
    assert [r.outcome for r in results] == [CommandOutcome.ACCEPTED] * 2
    assert len(rig.plc.command_writes) == 1  # written once
    outcomes = [e for e in rig.ledger.entries if e.result != "sending"]
    assert [e.parameters.get("joined_stop_in_flight", False) for e in outcomes] == [False, True]
    assert {e.result for e in outcomes} == {"accepted"}  # no false refusal


async def test_a_stop_that_cannot_be_written_is_logged_and_reported(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    reported: list[bool] = []

    async def undelivered() -> None:
        reported.append(True)

    executor = CommandExecutor(
        rig.plc, rig.clock, rig.view, rig.ledger, on_stop_undelivered=undelivered
    )
    rig.plc.is_up = False
    result = await executor.stop(APPROVER, "operator")
    assert result.outcome is CommandOutcome.LINK_DOWN
    assert "Stop the cell at its own panel" in result.detail
    assert reported == [True]
    assert any("could not be written" in r.getMessage() for r in caplog.records)
    assert rig.ledger.results == [("cell.command.stop", "link_down")]
