"""A robot fault mid-cycle, reset behind a second person's approval, against a real cell.

The operator asks from the console (the alarm's own words say to), a second person signs, the
approval service sends FAULT_RESET once (seen in the mock PLC's own journal), and the job the
fault interrupted resumes only after its own fresh approval. The MES can ask too, over OPC UA.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from asyncua import ua

from tests.cell_flow import (
    Operators,
    executed_since,
    job_where,
    journal_index,
    make_safe,
    mock_of,
)
from tests.conftest import RunningCell, wait_for
from tests.gateways.mes.mes_support import VENDOR_URI, connect

pytestmark = pytest.mark.timeout(240)
ROBOT_FAULT_CODE = 29  # register


def _alarm(client: Any, key: str) -> Any:
    return next((a for a in client.get("/api/alarms").json() if a["key"] == key), None)


def _sign(operators: Operators, approval_id: str) -> None:
    signed = operators.op2.post(
        f"/api/approvals/{approval_id}/approve", json={"password": "op2-sim"}
    )
    assert signed.status_code == 200, signed.text


def _hand_seat(holder: Any, to: Any, name: str) -> None:
    assert to.post("/api/seat/request").status_code == 200
    handed = holder.post("/api/seat/hand-over", json={"to": name})
    assert handed.status_code == 200, handed.text


async def _ask_over_opcua(cell: RunningCell) -> tuple[bool, str, str]:
    async with connect(cell) as mes:
        supervisor = await mes.cell.get_child(f"{mes.ns[VENDOR_URI]}:Supervisor")
        method = await supervisor.get_child(f"{mes.ns[VENDOR_URI]}:RequestFaultReset")
        request = ua.CallMethodRequest(
            ObjectId=supervisor.nodeid, MethodId=method.nodeid, InputArguments=[]
        )
        result = (await mes.client.uaclient.call([request]))[0]
        assert result.StatusCode.is_good(), result.StatusCode
        accepted, approval_id, detail = (v.Value for v in result.OutputArguments)
        return bool(accepted), str(approval_id), str(detail)


def test_a_robot_fault_is_reset_after_a_second_person_approves_and_the_job_resumes(
    running_cell: RunningCell,
) -> None:
    cell = running_cell
    make_safe(cell)
    mock = mock_of(cell)
    with Operators.of(cell) as operators:
        operators.run_job(cell, "FAULT-1", program=1, runs=8)
        wait_for(lambda: mock.registers(27, 1)[0] >= 2, 10, what="two cycles done")
        mock.inject("robot-fault", code=42)
        wait_for(lambda: job_where(operators.op1, "FAULT-1", "Interrupted"), 10, what="interrupted")
        alarm = wait_for(lambda: _alarm(operators.op1, "robot.fault"), 5, what="the alarm")
        assert "request a fault reset" in alarm["action"]
        before = journal_index(mock)

        asked = operators.op1.post("/api/cell/fault-reset")
        assert asked.status_code == 202, asked.text
        approval_id = asked.json()["approval_id"]
        pending = operators.op2.get("/api/approvals", params={"state": "pending"}).json()
        mine = next(a for a in pending if a["id"] == approval_id)
        assert (mine["action"], mine["requested_by"]) == ("fault_reset", "op1")
        assert executed_since(mock, before) == [], "nothing before the second signature"
        _sign(operators, approval_id)
        wait_for(lambda: mock.registers(ROBOT_FAULT_CODE, 1)[0] == 0, 5, what="fault reset")
        resets = [e for e in executed_since(mock, before) if e["command_name"] == "FAULT_RESET"]
        assert [(e["result"], e["source"]) for e in resets] == [("OK", "supervisor")]
        assert not [e for e in executed_since(mock, before) if e["command_name"] == "START"]

        # The job does not move again by itself: its resume needs its own approval. Resuming
        # needs the control seat, so op2 hands it to op1 and takes it back to sign.
        _hand_seat(operators.op2, operators.op1, "op1")
        resumed = operators.op1.post("/api/jobs/FAULT-1/resume", json={"reason": "fault fixed"})
        assert resumed.status_code == 200, resumed.text
        _hand_seat(operators.op1, operators.op2, "op2")
        operators.approve_pending("FAULT-1")
        job = wait_for(
            lambda: job_where(operators.op1, "FAULT-1", "Ended"), 60, what="the job ended"
        )
        assert job["result"] == "successful" and job["runs_completed"] == 8

        # The MES may ask as well; with no fault to reset, the approval service says so.
        accepted, approval_id, detail = asyncio.run(_ask_over_opcua(cell))
        assert not accepted and approval_id == "" and "no fault to reset" in detail
        mock.inject("robot-fault", code=7)
        wait_for(lambda: mock.registers(ROBOT_FAULT_CODE, 1)[0] == 7, 5, what="second fault")
        accepted, approval_id, detail = asyncio.run(_ask_over_opcua(cell))
        assert accepted and approval_id.startswith("apr-"), detail
        _sign(operators, approval_id)
        wait_for(lambda: mock.registers(ROBOT_FAULT_CODE, 1)[0] == 0, 5, what="reset again")
