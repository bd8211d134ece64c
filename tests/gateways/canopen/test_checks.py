"""The drive command checks on values and times handed in: frame, cell and drive."""

from __future__ import annotations

import dataclasses

import pytest

from cell import (
    Actor,
    CellMode,
    CellStatus,
    CommandFrame,
    CommandOutcome,
    DriveAction,
    DriveSnapshot,
    NmtState,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
    StopCause,
)
from cell import Cia402State as S
from gateways.canopen import CellView, DriveFrameChecks

MS = 1_000_000
NOW = 10_000 * MS


def _frame(seq: int = 1, **overrides: object) -> CommandFrame:
    values: dict[str, object] = {
        "seq": seq,
        "issued_ns": NOW - 10 * MS,
        "deadline_ns": NOW + 1000 * MS,
        "mode": CellMode.AUTO,
        "source": Actor("cell.approval", person="alice"),
        "approval_id": "ap-1",
        "safety_revision": 5,
    }
    values.update(overrides)
    return CommandFrame(**values)  # type: ignore[arg-type]


def _cell(**safety: object) -> CellView:
    values: dict[str, object] = {
        "revision": 5,
        "ok": True,
        "reasons": (),
        "stop_cause": StopCause.NONE,
        "mode": CellMode.AUTO,
        "age_ms": 10,
        "source": "test",
        "taken_at_ns": 0,
        "event_counter": 0,
        "link_up": True,
        "checked_at_mono_ns": NOW - 50 * MS,
    }
    values.update(safety)
    status = dataclasses.replace(CellStatus.unknown(), revision=2, link_up=True)
    return CellView(SafetySnapshot(**values), 0, status)  # type: ignore[arg-type]


def _drive(**overrides: object) -> DriveSnapshot:
    values: dict[str, object] = {
        "name": "conveyor",
        "node_id": 2,
        "present": True,
        "nmt": NmtState.OPERATIONAL,
        "state": S.SWITCH_ON_DISABLED,
        "heartbeat_fresh": True,
        "heartbeat_age_ms": 20,
    }
    values.update(overrides)
    return DriveSnapshot(**values)  # type: ignore[arg-type]


def test_a_good_frame_passes_once_and_its_seq_is_then_used() -> None:
    checks = DriveFrameChecks(data_age_limit_ms=500)
    assert checks.check_frame(_frame(3), NOW) is None
    replay = checks.check_frame(_frame(3), NOW)
    assert replay is not None and replay.outcome is CommandOutcome.REJECTED_REPLAYED
    older = checks.check_frame(_frame(2), NOW)
    assert older is not None and older.outcome is CommandOutcome.REJECTED_REPLAYED
    other_source = _frame(1, source=Actor("web"))
    assert checks.check_frame(other_source, NOW) is None  # seq is per source


@pytest.mark.parametrize(
    ("frame", "outcome"),
    [
        (_frame(0), CommandOutcome.INVALID),
        (_frame(1, source=Actor("")), CommandOutcome.INVALID),
        (_frame(1, deadline_ns=NOW - 1), CommandOutcome.REJECTED_LATE),
        (_frame(1, issued_ns=NOW + 1), CommandOutcome.REJECTED_LATE),
    ],
)
def test_bad_frames(frame: CommandFrame, outcome: CommandOutcome) -> None:
    verdict = DriveFrameChecks(500).check_frame(frame, NOW)
    assert verdict is not None and verdict.outcome is outcome
    assert "nothing was sent" in verdict.detail or outcome is CommandOutcome.INVALID


@pytest.mark.parametrize(
    ("cell", "frame", "outcome"),
    [
        (
            _cell(ok=False, reasons=(SafetyReason.LINK_DOWN,)),
            _frame(),
            CommandOutcome.REJECTED_UNSAFE,
        ),
        (_cell(checked_at_mono_ns=NOW - 600 * MS), _frame(), CommandOutcome.REJECTED_UNSAFE),
        (_cell(age_ms=520), _frame(), CommandOutcome.REJECTED_UNSAFE),
        (_cell(checked_at_mono_ns=0), _frame(), CommandOutcome.REJECTED_UNSAFE),
        (_cell(mode=CellMode.T1), _frame(), CommandOutcome.REJECTED_WRONG_MODE),
        (_cell(), _frame(safety_revision=6), CommandOutcome.REJECTED_STALE_SAFETY),
    ],
)
def test_the_cell_must_be_safe_now(
    cell: CellView, frame: CommandFrame, outcome: CommandOutcome
) -> None:
    verdict = DriveFrameChecks(500).check_cell(DriveAction.ENABLE, frame, cell, NOW)
    assert verdict is not None and verdict.outcome is outcome, verdict


def test_a_frame_made_before_the_last_degradation_is_stale() -> None:
    cell = dataclasses.replace(_cell(revision=9), degraded_at_revision=8)
    verdict = DriveFrameChecks(500).check_cell(
        DriveAction.ENABLE, _frame(safety_revision=7), cell, NOW
    )
    assert verdict is not None and verdict.outcome is CommandOutcome.REJECTED_STALE_SAFETY
    fresh = _frame(safety_revision=9)
    assert DriveFrameChecks(500).check_cell(DriveAction.ENABLE, fresh, cell, NOW) is None


@pytest.mark.parametrize("action", [DriveAction.ENABLE, DriveAction.FAULT_RESET])
@pytest.mark.parametrize(
    "status",
    [
        dataclasses.replace(
            CellStatus.unknown(), revision=2, link_up=True, robot_mode=RobotMode.RUNNING
        ),
        dataclasses.replace(CellStatus.unknown(), revision=2, link_up=True, program_running=True),
        dataclasses.replace(
            CellStatus.unknown(), revision=2, link_up=True, robot_mode=RobotMode.HELD
        ),
        CellStatus.unknown(),  # nothing known: not proven still
    ],
)
def test_no_enable_or_reset_while_the_cell_may_move(
    action: DriveAction, status: CellStatus
) -> None:
    cell = dataclasses.replace(_cell(), status=status)
    verdict = DriveFrameChecks(500).check_cell(action, _frame(), cell, NOW)
    assert verdict is not None and verdict.outcome is CommandOutcome.REJECTED_NOT_READY
    assert "moving" in verdict.detail


@pytest.mark.parametrize(
    ("action", "drive", "outcome"),
    [
        (DriveAction.ENABLE, _drive(present=False), CommandOutcome.LINK_DOWN),
        (DriveAction.ENABLE, _drive(heartbeat_fresh=False), CommandOutcome.REJECTED_NOT_READY),
        (DriveAction.ENABLE, _drive(heartbeat_lost=True), CommandOutcome.REJECTED_NOT_READY),
        (DriveAction.ENABLE, _drive(state=S.FAULT), CommandOutcome.REJECTED_NOT_READY),
        (
            DriveAction.ENABLE,
            _drive(nmt=NmtState.PRE_OPERATIONAL),
            CommandOutcome.REJECTED_NOT_READY,
        ),
        (DriveAction.FAULT_RESET, _drive(), CommandOutcome.REJECTED_NOT_READY),
        (
            DriveAction.FAULT_RESET,
            _drive(state=S.FAULT, heartbeat_fresh=False),
            CommandOutcome.REJECTED_NOT_READY,
        ),
        (DriveAction.FAULT_RESET, _drive(present=False, state=S.FAULT), CommandOutcome.LINK_DOWN),
    ],
)
def test_the_drive_must_allow_the_action(
    action: DriveAction, drive: DriveSnapshot, outcome: CommandOutcome
) -> None:
    verdict = DriveFrameChecks(500).check_drive(action, drive, True, NOW)
    assert verdict is not None and verdict.outcome is outcome, verdict


def test_what_the_drive_checks_let_through() -> None:
    checks = DriveFrameChecks(500)
    assert checks.check_drive(DriveAction.ENABLE, _drive(), True, NOW) is None
    assert checks.check_drive(DriveAction.FAULT_RESET, _drive(state=S.FAULT), True, NOW) is None
    lost_but_back = _drive(heartbeat_lost=True)
    assert checks.check_drive(DriveAction.FAULT_RESET, lost_but_back, True, NOW) is None
    down = checks.check_drive(DriveAction.ENABLE, _drive(), False, NOW)
    assert down is not None and down.outcome is CommandOutcome.LINK_DOWN


def test_disable_is_only_noted() -> None:
    checks = DriveFrameChecks(500)
    assert checks.check_frame(_frame(4), NOW) is None
    unsafe = _cell(ok=False)
    late = _frame(4, deadline_ns=NOW - 5 * MS)
    notes = checks.disable_notes(late, unsafe, NOW)
    assert notes == {"frame_late_ms": 5.0, "frame_seq_reused": True, "safety_ok": False}
