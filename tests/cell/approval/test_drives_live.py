"""Drive commands behind approval, against a real `cell run --sim`: the console asks (web ->
jobs -> approval), a person signs, the approval service sends the command through the CANopen
gateway, and the mock's simulated CiA 402 drives show what reached the bus (its CAN journal,
every frame they received) and the state they are in.

One cell for the module; every test leaves it safe, idle and with both drives healthy.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from tests.cell.approval.drives_support import (
    FAULT_RESET_BIT,
    approval,
    ask,
    controlwords,
    drive_cell,
    drives,
    sign,
    sign_when_safe,
    state_of,
)
from tests.cell_flow import Operators, mock_of
from tests.conftest import RunningCell, wait_for

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One simulated cell for the module."""
    with drive_cell(tmp_path_factory.mktemp("drives")) as running:
        yield running


def test_an_enable_asked_by_op1_and_approved_by_op2_reaches_the_drive_once(
    cell: RunningCell,
) -> None:
    mock = mock_of(cell)
    assert state_of(mock, "conveyor") == "switch on disabled"
    with Operators.of(cell) as operators:
        before = mock.can_journal_next()
        approval_id = ask(operators.op1, "conveyor", "enable")
        pending = approval(operators.op2, approval_id)
        assert (pending["action"], pending["state"], pending["requested_by"]) == (
            "drive_enable",
            "pending",
            "op1",
        )
        time.sleep(0.5)
        assert controlwords(mock, before, "conveyor") == [], "nothing before a signature"
        sign_when_safe(cell, operators.op2, approval_id)
        wait_for(lambda: state_of(mock, "conveyor") == "operation enabled", 5, what="enabled")
        words = controlwords(mock, before, "conveyor")
        # Shutdown, switch on, enable operation (CiA 402): the drive's own journal.
        assert words and words[-1] & 0x000F == 0x000F, [hex(w) for w in words]
        done = approval(operators.op2, approval_id)
        assert (done["state"], done["decided_by"]) == ("executed", "op2")
        again = sign(operators.op2, approval_id, "op2-sim")
        assert again.status_code == 409, again.text
        assert controlwords(mock, before, "conveyor") == words, "sent once, never again"
        assert drives(cell)["conveyor"]["state_text"] == "Operation enabled"

        # Switching it off again is a signed request too, but needs no second person.
        off = ask(operators.op2, "conveyor", "disable")
        sign_when_safe(cell, operators.op2, off)
        wait_for(lambda: state_of(mock, "conveyor") != "operation enabled", 5, what="disabled")
        assert approval(operators.op2, off)["state"] == "executed"


def test_four_eyes_refuses_self_approval_of_an_enable(cell: RunningCell) -> None:
    mock = mock_of(cell)
    with Operators.of(cell) as operators:
        before = mock.can_journal_next()
        approval_id = ask(operators.op2, "gripper", "enable")
        own = sign(operators.op2, approval_id, "op2-sim")
        assert own.status_code == 403, own.text
        assert "four-eyes: op2 asked for this, so another person must approve it" in own.text
        assert approval(operators.op2, approval_id)["state"] == "pending"
        time.sleep(0.5)
        assert controlwords(mock, before, "gripper") == []
        assert state_of(mock, "gripper") == "switch on disabled"
        rejected = operators.op1.post(
            f"/api/approvals/{approval_id}/reject",
            json={"password": "op1-sim", "comment": "not needed"},
        )
        assert rejected.status_code == 200, rejected.text


def test_a_fault_reset_without_approval_never_reaches_the_bus(cell: RunningCell) -> None:
    mock = mock_of(cell)
    with Operators.of(cell) as operators:
        mock.inject("drive-emcy", drive="gripper", code=0x2310)
        wait_for(lambda: drives(cell)["gripper"]["condition"] == "fault", 5, what="gripper faulted")
        mock.clear("drive-emcy")  # the over-current's cause is gone; the drive stays in fault
        before = mock.can_journal_next()
        approval_id = ask(operators.op1, "gripper", "fault-reset")
        time.sleep(1.0)
        words = controlwords(mock, before, "gripper")
        assert not [w for w in words if w & FAULT_RESET_BIT], [hex(w) for w in words]
        assert state_of(mock, "gripper") == "fault"
        sign_when_safe(cell, operators.op2, approval_id)
        wait_for(lambda: state_of(mock, "gripper") == "switch on disabled", 5, what="reset")
        assert [w for w in controlwords(mock, before, "gripper") if w & FAULT_RESET_BIT]
        wait_for(lambda: drives(cell)["gripper"]["healthy"], 10, what="gripper healthy")
