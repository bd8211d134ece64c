"""Drive commands behind approval: enable, disable and fault reset of one drive are asked,
signed (four eyes for enable and fault reset), checked against the drive board and the cell,
and sent once to the CANopen gateway in a frame naming their approver."""

from __future__ import annotations

import dataclasses
from collections.abc import AsyncIterator

import pytest

from cell import (
    Actor,
    AlarmInfo,
    AlarmPriority,
    AlarmState,
    ApprovalAction,
    ApprovalRecord,
    ApprovalRequest,
    ApprovalState,
    CellMode,
    CommandOutcome,
    CommandResult,
    RobotMode,
)
from cell._drivetypes import Cia402State, DriveAction, DriveEmcy
from cell.approval import POLICIES, ActionPolicy, ApprovalService, ApprovalStore, IdentityService
from tests.cell.approval.conftest import (
    EXPIRY_S,
    Cell,
    approve,
    drive_board,
    estop_snapshot,
    healthy_drive,
    open_approvals,
    safe_snapshot,
    settle,
)


def drive_request(
    action: ApprovalAction = ApprovalAction.DRIVE_ENABLE,
    drive: str = "conveyor",
    person: str = "op1",
) -> ApprovalRequest:
    """A drive action as the jobs service relays it from the console."""
    return ApprovalRequest(
        action=action,
        job_order_id="",
        program=0,
        runs=1,
        requester=Actor(service="jobs", person=person, terminal="console-1"),
        via="web",
        parameters={"drive": drive},
    )


def _alarm(key: str, text: str) -> AlarmInfo:
    return AlarmInfo(
        key=key,
        text=text,
        priority=AlarmPriority.HIGH,
        state=AlarmState.UNACK_ACTIVE,
        latched=True,
        shelved=False,
        suppressed=False,
        out_of_service=False,
        first_out=False,
        chattering=False,
        silenced=False,
        since_ns=1,
        action="Look at the drive, then reset this alarm.",
    )


FAULTED_GRIPPER = healthy_drive(
    "gripper",
    3,
    state=Cia402State.FAULT,
    statusword=0x0008,
    last_emcy=DriveEmcy(0x2310, 0x03, "Continuous over-current", 5, True),
)
LOST_CONVEYOR = healthy_drive("conveyor", 2, heartbeat_fresh=False, heartbeat_lost=True)


@pytest.fixture
async def service(cell: Cell, identity: IdentityService) -> AsyncIterator[ApprovalService]:
    """The approval service with the cell's drive board and its drives' DriveCommand."""
    async with open_approvals(cell, identity, drives=True) as approvals:
        yield approvals


async def _state(service: ApprovalService, approval_id: str) -> ApprovalRecord:
    record = await service.get(approval_id)
    assert record is not None
    return record


async def test_an_enable_asked_by_one_and_approved_by_another_is_sent_once(
    service: ApprovalService, cell: Cell
) -> None:
    asked = await service.ask(drive_request())
    assert asked.accepted, asked.reason
    assert cell.drive_port.calls == [], "nothing goes out before a signature"
    own = await service.sign(asked.approval_id, approve("op1"))
    assert not own.accepted
    assert own.reason == "four-eyes: op1 asked for this, so another person must approve it"
    decision = await service.sign(asked.approval_id, approve("op2"))
    assert decision.accepted, decision.reason
    assert decision.reason == "approved; drive conveyor enable accepted"
    assert cell.drive_port.sent == [(DriveAction.ENABLE, "conveyor")]
    frame = cell.drive_port.calls[0][1]
    assert frame.approval_id == asked.approval_id
    assert (frame.source.service, frame.source.person) == ("cell.approval", "op2")
    assert frame.mode is CellMode.AUTO and frame.safety_revision == cell.safety.latest.revision
    assert frame.deadline_ns > frame.issued_ns == cell.clock.monotonic_ns()
    assert (await _state(service, asked.approval_id)).state is ApprovalState.EXECUTED
    entry = cell.ledger.last("approval.drive_command")
    assert (entry.person, entry.result) == ("op2", "accepted")
    assert entry.parameters["drive"] == "conveyor" and entry.parameters["command"] == "enable"
    assert cell.ledger.last("approval.request").parameters["drive"] == "conveyor"
    again = await service.sign(asked.approval_id, approve("sup1"))
    assert not again.accepted and again.reason == "the request is executed, not pending"
    assert len(cell.drive_port.calls) == 1


async def test_a_fault_reset_needs_four_eyes_and_a_disable_does_not(
    service: ApprovalService, cell: Cell
) -> None:
    await cell.drives.publish(drive_board(2, gripper=FAULTED_GRIPPER))
    reset = await service.ask(drive_request(ApprovalAction.DRIVE_FAULT_RESET, "gripper"))
    assert reset.accepted, reset.reason
    own = await service.sign(reset.approval_id, approve("op1"))
    assert not own.accepted and own.reason.startswith("four-eyes")
    assert cell.ledger.last("approval.sign_refused").result == "four_eyes"
    off = await service.ask(drive_request(ApprovalAction.DRIVE_DISABLE, "conveyor"))
    assert off.accepted, off.reason
    signed = await service.sign(off.approval_id, approve("op1"))
    assert signed.accepted and signed.reason == "approved; drive conveyor disable accepted"
    assert cell.drive_port.sent == [(DriveAction.DISABLE, "conveyor")]
    entry = cell.ledger.last("approval.approve")
    assert entry.person == "op1" and entry.parameters["drive"] == "conveyor"


async def test_four_eyes_is_configured_per_action(cell: Cell, identity: IdentityService) -> None:
    policies = dict(POLICIES) | {
        ApprovalAction.DRIVE_ENABLE: ActionPolicy(
            ApprovalAction.DRIVE_ENABLE, executable=True, four_eyes=False
        ),
        ApprovalAction.DRIVE_DISABLE: ActionPolicy(ApprovalAction.DRIVE_DISABLE, executable=True),
    }
    async with open_approvals(cell, identity, drives=True, policies=policies) as service:
        enable = await service.ask(drive_request())
        assert (await service.sign(enable.approval_id, approve("op1"))).accepted
        off = await service.ask(drive_request(ApprovalAction.DRIVE_DISABLE))
        own = await service.sign(off.approval_id, approve("op1"))
        assert not own.accepted and own.reason.startswith("four-eyes")
    assert cell.drive_port.sent == [(DriveAction.ENABLE, "conveyor")]


@pytest.mark.parametrize(
    ("request_", "reason"),
    [
        (
            drive_request(drive="spindle"),
            "'spindle' is not one of the cell's drives (conveyor, gripper)",
        ),
        (
            dataclasses.replace(drive_request(), parameters={}),
            "drive_enable names its drive and nothing else (parameter drive)",
        ),
        (
            dataclasses.replace(drive_request(), parameters={"drive": "conveyor", "speed": "9"}),
            "drive_enable names its drive and nothing else (parameter drive)",
        ),
        (
            dataclasses.replace(drive_request(), program=2),
            "a drive command names no program and runs once (program 0, runs 1)",
        ),
        (drive_request(person="viewer"), "viewer (viewer) may not ask for approval"),
    ],
)
async def test_a_drive_request_that_may_not_be_asked_is_refused_and_recorded(
    service: ApprovalService, cell: Cell, request_: ApprovalRequest, reason: str
) -> None:
    outcome = await service.ask(request_)
    assert not outcome.accepted and outcome.reason == reason
    refused = cell.ledger.last("approval.request")
    assert refused.result == "refused" and refused.parameters["reason"] == reason


async def test_a_service_without_drives_refuses_drive_actions(
    approvals: ApprovalService,
) -> None:
    outcome = await approvals.ask(drive_request())
    assert not outcome.accepted
    assert outcome.reason == "'conveyor' is not one of the cell's drives (none configured)"


async def _moving(cell: Cell) -> None:
    latest = cell.status.latest
    await cell.status.publish(
        dataclasses.replace(
            latest,
            revision=latest.revision + 1,
            robot_mode=RobotMode.RUNNING,
            program_running=True,
            read_at_mono_ns=cell.clock.monotonic_ns(),
        )
    )
    await settle()


async def test_enable_and_fault_reset_wait_for_a_still_cell_and_a_disable_does_not(
    service: ApprovalService, cell: Cell
) -> None:
    await cell.drives.publish(drive_board(2, gripper=FAULTED_GRIPPER))
    await _moving(cell)
    enable = await service.ask(drive_request())
    assert not enable.accepted
    assert enable.reason == (
        "the cell is running: drive conveyor is enabled only while it stands still"
    )
    reset = await service.ask(drive_request(ApprovalAction.DRIVE_FAULT_RESET, "gripper"))
    assert (
        not reset.accepted and "drive gripper is fault-reset only while it stands" in reset.reason
    )
    off = await service.ask(drive_request(ApprovalAction.DRIVE_DISABLE))
    assert off.accepted, off.reason


@pytest.mark.parametrize(
    ("action", "drive", "reason"),
    [
        (
            ApprovalAction.DRIVE_ENABLE,
            "gripper",
            "drive gripper in fault (Continuous over-current, EMCY 0x2310); it cannot be enabled",
        ),
        (
            ApprovalAction.DRIVE_ENABLE,
            "conveyor",
            "drive conveyor heartbeat lost; it cannot be enabled",
        ),
        (ApprovalAction.DRIVE_FAULT_RESET, "gripper", ""),
        (ApprovalAction.DRIVE_FAULT_RESET, "conveyor", ""),
    ],
)
async def test_what_a_drive_state_allows(
    service: ApprovalService, cell: Cell, action: ApprovalAction, drive: str, reason: str
) -> None:
    await cell.drives.publish(drive_board(2, gripper=FAULTED_GRIPPER, conveyor=LOST_CONVEYOR))
    outcome = await service.ask(drive_request(action, drive))
    assert outcome.accepted is (not reason) and outcome.reason == (reason or "waiting for approval")


async def test_a_fault_reset_of_a_healthy_drive_is_refused(
    service: ApprovalService,
) -> None:
    outcome = await service.ask(drive_request(ApprovalAction.DRIVE_FAULT_RESET, "gripper"))
    assert not outcome.accepted
    assert outcome.reason == (
        "drive gripper reports no fault and its heartbeat is not lost: nothing to reset"
    )


async def test_a_fault_reset_forgives_only_the_drives_own_alarms(
    service: ApprovalService, cell: Cell
) -> None:
    await cell.drives.publish(drive_board(2, conveyor=LOST_CONVEYOR))
    own = _alarm("drive.conveyor.heartbeat", "Drive conveyor heartbeat lost")
    await cell.alarms.publish((own,))
    reset = await service.ask(drive_request(ApprovalAction.DRIVE_FAULT_RESET, "conveyor"))
    assert reset.accepted, reset.reason
    other = _alarm("drive.gripper.emcy", "Drive gripper emergency")
    await cell.alarms.publish((own, other))
    refused = await service.sign(reset.approval_id, approve("op2"))
    assert not refused.accepted
    assert refused.reason == (
        "not approved: a latched alarm is not reset: Drive gripper emergency "
        "(drive.gripper.emcy); reset it on the Alarms page first; the request stays pending"
    )
    await cell.alarms.publish((own,))
    signed = await service.sign(reset.approval_id, approve("op2"))
    assert signed.accepted and signed.reason == "approved; drive conveyor fault_reset accepted"
    assert cell.drive_port.sent == [(DriveAction.FAULT_RESET, "conveyor")]
    # Once the drive is back, enabling it needs its alarm reset first.
    await cell.drives.publish(drive_board(3))
    enable = await service.ask(drive_request())
    assert not enable.accepted and "(drive.conveyor.heartbeat)" in enable.reason


@pytest.mark.parametrize(
    "unsafe",
    [
        (
            "safety",
            "safety is not ok (Emergency stop pressed; Safety reset required (press the reset "
            "button at the cell))",
        ),
        ("t1", "the cell is in t1, not auto"),
        ("bus", "the drive state is unknown (nothing from gateways.canopen for 600 ms)"),
    ],
)
async def test_enable_and_reset_wait_for_a_safe_cell_and_a_known_board_a_disable_for_the_board(
    service: ApprovalService, cell: Cell, unsafe: tuple[str, str]
) -> None:
    kind, reason = unsafe
    if kind == "safety":
        await cell.safety.publish(estop_snapshot(2))
    elif kind == "t1":
        await cell.safety.publish(safe_snapshot(2, CellMode.T1))
    else:
        await cell.drives.publish(
            cell.drives.latest.lost("nothing from gateways.canopen for 600 ms")
        )
    for action in (ApprovalAction.DRIVE_ENABLE, ApprovalAction.DRIVE_FAULT_RESET):
        outcome = await service.ask(drive_request(action))
        assert not outcome.accepted and outcome.reason == reason, action
    assert cell.drive_port.calls == []
    # Switching a drive off is never held up by an unsafe cell; only a board nobody trusts
    # (the drive cannot be reached through it) stops it.
    off = await service.ask(drive_request(ApprovalAction.DRIVE_DISABLE))
    if kind == "bus":
        assert not off.accepted and off.reason == reason
    else:
        assert off.accepted, off.reason


async def test_a_state_that_changed_after_the_request_is_caught_at_signing(
    service: ApprovalService, cell: Cell
) -> None:
    asked = await service.ask(drive_request())
    assert asked.accepted
    await cell.drives.publish(drive_board(2, conveyor=LOST_CONVEYOR))
    refused = await service.sign(asked.approval_id, approve("op2"))
    assert not refused.accepted
    assert refused.reason == (
        "not approved: drive conveyor heartbeat lost; it cannot be enabled; "
        "the request stays pending"
    )
    assert cell.drive_port.calls == []
    assert (await _state(service, asked.approval_id)).state is ApprovalState.PENDING


async def test_a_refused_or_unreachable_gateway_fails_the_approval(
    service: ApprovalService, cell: Cell
) -> None:
    cell.drive_port.answer = CommandResult(
        CommandOutcome.REJECTED_NOT_READY, "drive conveyor is not in a state that allows it"
    )
    first = await service.ask(drive_request())
    decided = await service.sign(first.approval_id, approve("op2"))
    assert decided.accepted and decided.reason.endswith("rejected_not_ready")
    record = await _state(service, first.approval_id)
    assert record.state is ApprovalState.FAILED
    assert record.reason == "drive conveyor is not in a state that allows it"
    cell.drive_port.raises = ConnectionError("gateway gone")
    second = await service.ask(drive_request())
    await service.sign(second.approval_id, approve("op2"))
    record = await _state(service, second.approval_id)
    assert record.state is ApprovalState.FAILED and "could not be reached" in record.reason
    assert cell.ledger.last("approval.drive_command").result == "link_down"
    assert len(cell.drive_port.calls) == 2, "each approval sent once, never again"


async def test_a_drive_command_left_executing_by_a_crash_is_failed_and_never_sent(
    cell: Cell, identity: IdentityService
) -> None:
    now_ns = cell.clock.wall_ns()
    record = ApprovalRecord(
        approval_id="apr-drive",
        request=drive_request(),
        state=ApprovalState.PENDING,
        requested_at_ns=now_ns,
        expires_at_ns=now_ns + round(EXPIRY_S * 1e9),
        safety_then=safe_snapshot(),
    )
    store = ApprovalStore(cell.tmp_path / "approvals.sqlite3")
    store.insert(record)
    assert store.transition("apr-drive", [ApprovalState.PENDING], ApprovalState.APPROVED)
    assert store.transition("apr-drive", [ApprovalState.APPROVED], ApprovalState.EXECUTING)
    store.close()
    async with open_approvals(cell, identity, drives=True) as service:
        failed = await _state(service, "apr-drive")
        assert failed.state is ApprovalState.FAILED and failed.request.drive == "conveyor"
        again = await service.sign("apr-drive", approve("op2"))
        assert not again.accepted
    assert cell.drive_port.calls == []
    assert cell.port.calls == [], "a drive command runs no cycle: no restart stop"
