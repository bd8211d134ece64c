"""The MES side of a real `cell run --sim`: an asyncua client drives the ISA-95 job methods.

Every process is real: MES client → gateways.mes (OPC UA) → jobs → approval (an operator signs
over HTTP) → PLC gateway → mock PLC. Calls go through the low-level Call service so that
UNCERTAIN results keep their ReturnStatus.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import httpx
import pytest
from asyncua import ua

from tests.conftest import RunningCell, wait_for
from tests.gateways.mes.mes_support import (
    RS_INVALID_REQUEST,
    RS_INVALID_STATE,
    RS_OK,
    RS_UNKNOWN_ID,
    Mes,
    comments,
    connect,
    eventually,
    job_order,
    return_status,
)

pytestmark = pytest.mark.timeout(120)


def _pending_for(client: httpx.Client, job_id: str) -> Any:
    response = client.get("/api/approvals")
    assert response.status_code == 200, response.text
    mine = [a for a in response.json() if a["job_id"] == job_id and a["state"] == "pending"]
    return mine[0] if mine else None


def _approve(cell: RunningCell, job_id: str) -> dict[str, Any]:
    op1, op2 = cell.client("op1", "op1-sim"), cell.client("op2", "op2-sim")
    approval = wait_for(lambda: _pending_for(op1, job_id), 10, what="a pending approval")
    assert op2.post("/api/seat/take").status_code == 200
    try:
        signed = op2.post(f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"})
        assert signed.status_code == 200, signed.text
    finally:
        op2.post("/api/seat/release")
    return dict(approval)


def _top_states(events: list[Any], job_id: str) -> list[str]:
    states: list[str] = []
    for event in events:
        if event.JobOrder is None or event.JobOrder.JobOrderID != job_id:
            continue
        state = event.JobState[0].StateText.Text
        if not states or states[-1] != state:
            states.append(state)
    return states


def _parameter(response: Any, name: str) -> Any:
    return next(p.Value.Value for p in response.JobResponseData if name == p.ID)


async def test_a_job_stored_over_opc_ua_runs_after_an_operator_approves(
    shared_cell: RunningCell,
) -> None:
    wait_for(lambda: shared_cell.status()["safety"]["ok"], 15, what="safe")
    async with connect(shared_cell, events=True) as mes:
        stored = await mes.store(job_order("MES-1", program="2", runs=2))
        assert stored.StatusCode.is_good(), stored.StatusCode
        assert return_status(stored) == RS_OK
        assert await eventually(lambda: _is(mes, "MES-1", "NotAllowedToStart"), 5, "MES-1 listed")

        started = await mes.control_call("Start", "MES-1")
        assert started.StatusCode.is_good() and return_status(started) == RS_OK

        # Start only asks for an approval; nothing moves until a second person signs.
        approval = _approve(shared_cell, "MES-1")
        assert approval["requested_via"] == "mes"
        assert approval["requested_by"] == "mes"  # the OPC UA user, not the gateway
        assert approval["program"] == 2

        await eventually(lambda: _is(mes, "MES-1", "Running"), 15, "MES-1 running", 0.05)
        await eventually(lambda: _is(mes, "MES-1", "Ended"), 60, "MES-1 ended", 0.2)

        asked = await mes.call(mes.results, "RequestJobResponseByJobOrderID", ua.Variant("MES-1"))
        assert asked.StatusCode.is_good() and return_status(asked) == RS_OK
        response = asked.OutputArguments[0].Value
        assert response.JobOrderID == "MES-1"
        assert response.JobState[0].StateText.Text == "Ended"
        assert _parameter(response, "RunsCompleted") == 2
        assert _parameter(response, "JobResult") == 1  # Successful

        responses = await mes.response_list()
        assert [r.JobOrderID for r in responses if r.JobOrderID == "MES-1"] == ["MES-1"]

        cleared = await mes.control_call("Clear", "MES-1")
        assert cleared.StatusCode.is_good() and return_status(cleared) == RS_OK
        await eventually(lambda: _gone(mes, "MES-1"), 5, "MES-1 removed")
        await eventually(lambda: _removal_seen(mes.events, "MES-1"), 5, "the removal event", 0.05)

        assert _top_states(mes.events, "MES-1") == [
            "NotAllowedToStart",
            "AllowedToStart",
            "Running",
            "Ended",
        ]
        ended = [e for e in mes.events if e.JobState[0].StateText.Text == "Ended"]
        assert ended and ended[-1].JobResponse is not None
        assert _parameter(ended[-1].JobResponse, "RunsCompleted") == 2
        first = mes.events[0]
        assert first.JobOrder.WorkMasterID[0].ID == "2"
        runs = next(p for p in first.JobOrder.JobOrderParameters if p.ID == "RunsPlanned")
        assert runs.Value == ua.Variant(2, ua.VariantType.UInt32)

        # A cleared job's results stay available by id.
        again = await mes.call(mes.results, "RequestJobResponseByJobOrderID", ua.Variant("MES-1"))
        assert return_status(again) == RS_OK


async def _is(mes: Mes, job_id: str, state: str) -> bool:
    return await mes.state_of(job_id) == state


async def _gone(mes: Mes, job_id: str) -> bool:
    return await mes.state_of(job_id) is None


async def _removal_seen(events: list[Any], job_id: str) -> bool:
    return any(
        e.JobOrder.JobOrderID == job_id and "removed" in (e.Message.Text or "") for e in events
    )


ID_METHODS = ("Start", "RevokeStart", "Pause", "Resume", "Stop", "Abort", "Cancel", "Clear")
ORDER_METHODS = ("Store", "StoreAndStart", "Update")


async def test_wrong_arguments_get_the_call_service_answers_and_change_nothing(
    shared_cell: RunningCell,
) -> None:
    async with connect(shared_cell) as mes:
        before = await mes.job_list()
        good_order = ua.Variant(job_order("NOPE-1"))
        for name in ORDER_METHODS:
            missing = await mes.call(mes.control, name, good_order)
            assert missing.StatusCode.name == "BadArgumentsMissing", name
            extra = await mes.call(mes.control, name, good_order, comments(), ua.Variant(1))
            assert extra.StatusCode.name == "BadTooManyArguments", name
            wrong = await mes.call(mes.control, name, ua.Variant("not an order"), comments())
            assert wrong.StatusCode.name == "BadInvalidArgument", name
            assert [r.name for r in wrong.InputArgumentResults] == ["BadTypeMismatch", "Good"]
            scalar = await mes.call(
                mes.control, name, good_order, ua.Variant(ua.LocalizedText("c"))
            )
            assert scalar.StatusCode.name == "BadInvalidArgument", name
            assert [r.name for r in scalar.InputArgumentResults] == ["Good", "BadTypeMismatch"]
        for name in ID_METHODS:
            none = await mes.call(mes.control, name)
            assert none.StatusCode.name == "BadArgumentsMissing", name
            extra = await mes.call(mes.control, name, ua.Variant("X"), comments(), comments())
            assert extra.StatusCode.name == "BadTooManyArguments", name
            number = await mes.call(
                mes.control, name, ua.Variant(7, ua.VariantType.Int32), comments()
            )
            assert number.StatusCode.name == "BadInvalidArgument", name
            unknown = await mes.control_call(name, "NO-SUCH-JOB")
            assert unknown.StatusCode.name == "Uncertain", name
            assert return_status(unknown) == RS_UNKNOWN_ID, name
        for name in ("RequestJobResponseByJobOrderID", "RequestJobResponseByJobOrderState"):
            none = await mes.call(mes.results, name)
            assert none.StatusCode.name == "BadArgumentsMissing", name
        unknown = await mes.call(
            mes.results, "RequestJobResponseByJobOrderID", ua.Variant("NO-SUCH-JOB")
        )
        assert unknown.StatusCode.name == "Uncertain"
        assert return_status(unknown) == RS_UNKNOWN_ID
        bad_state = ua.ISA95StateDataType(
            BrowsePath=ua.RelativePath(), StateText=ua.LocalizedText("x"), StateNumber=99
        )
        by_state = await mes.call(
            mes.results,
            "RequestJobResponseByJobOrderState",
            ua.Variant([bad_state], ua.VariantType.ExtensionObject),
        )
        assert by_state.StatusCode.name == "Uncertain"
        assert return_status(by_state) == RS_INVALID_REQUEST

        # A method called on an object it does not belong to.
        request = ua.CallMethodRequest(
            ObjectId=mes.results.nodeid,
            MethodId=(await mes.method(mes.control, "Start")).nodeid,
            InputArguments=[ua.Variant("X"), comments()],
        )
        misplaced = (await mes.client.uaclient.call([request]))[0]
        assert misplaced.StatusCode.name == "BadMethodInvalid"

        # Well-typed orders the cell cannot take: ReturnStatus bit 32 (invalid request).
        for order in (
            job_order("BAD-PROGRAM", program="9"),
            job_order("BAD-PROGRAM-ID", program="two"),
            job_order("BAD-RUNS", runs=ua.Variant("two", ua.VariantType.String)),
            job_order("", program="2"),
        ):
            refused = await mes.store(order)
            assert refused.StatusCode.name == "Uncertain", order.JobOrderID
            assert return_status(refused) == RS_INVALID_REQUEST, order.JobOrderID
        no_program = job_order("NO-PROGRAM")
        no_program.WorkMasterID = []
        assert return_status(await mes.store(no_program)) == RS_INVALID_REQUEST

        await asyncio.sleep(0.6)  # two polls of the job store
        assert await mes.job_list() == before

        # Wrong state: a stored, not started job cannot be paused, resumed or stopped.
        assert return_status(await mes.store(job_order("STATE-1"))) == RS_OK
        await eventually(lambda: _is(mes, "STATE-1", "NotAllowedToStart"), 5, "STATE-1 listed")
        for name in ("Pause", "Resume", "Stop", "Clear"):
            refused = await mes.control_call(name, "STATE-1")
            assert refused.StatusCode.name == "Uncertain", name
            assert return_status(refused) == RS_INVALID_STATE, name
        duplicate = await mes.store(job_order("STATE-1"))
        assert duplicate.StatusCode.name == "Uncertain"
        assert not return_status(duplicate) & RS_OK
        await asyncio.sleep(0.6)
        assert await mes.state_of("STATE-1") == "NotAllowedToStart"
        cancelled = await mes.control_call("Cancel", "STATE-1")
        assert return_status(cancelled) == RS_OK
        await eventually(lambda: _gone(mes, "STATE-1"), 5, "STATE-1 cancelled")


async def test_reads_are_not_held_up_by_a_stuck_jobs_service(shared_cell: RunningCell) -> None:
    import os
    import signal

    jobs_pid = shared_cell.run_info()["services"]["jobs"]["pid"]  # type: ignore[index]
    async with connect(shared_cell) as mes:
        state = await mes.cell.get_child(
            [
                f"{mes.ns['urn:cell-supervisor:opcua:cell']}:Supervisor",
                f"{mes.ns['urn:cell-supervisor:opcua:cell']}:CellState",
            ]
        )
        await state.read_value()
        os.kill(int(jobs_pid), signal.SIGSTOP)
        try:
            store = asyncio.ensure_future(mes.store(job_order("LATE-1")))
            await asyncio.sleep(0.005)  # the Store is on the wire first
            started = time.perf_counter()
            await state.read_value()
            read_ms = (time.perf_counter() - started) * 1000
            answer = await store
        finally:
            os.kill(int(jobs_pid), signal.SIGCONT)
        print(f"read behind a Store to a stopped jobs service: {read_ms:.1f} ms")
        assert read_ms < 100, f"a read waited {read_ms:.1f} ms behind a stuck Store"
        assert answer.StatusCode.name == "Uncertain"
        assert return_status(answer) & (1 << 4) and return_status(answer) & (1 << 33)
        # The request was not withdrawn: once the jobs service runs again it is stored.
        await eventually(lambda: _is(mes, "LATE-1", "NotAllowedToStart"), 10, "LATE-1 stored")
        assert return_status(await mes.control_call("Cancel", "LATE-1")) == RS_OK
