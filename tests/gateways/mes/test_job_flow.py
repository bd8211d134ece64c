"""The MES side of a real `cell run --sim`: an asyncua client drives the ISA-95 job methods.

Every process is real: MES client → gateways.mes (OPC UA) → jobs → approval (an operator signs
over HTTP) → PLC gateway → mock PLC. Calls go through the low-level Call service so that
UNCERTAIN results keep their ReturnStatus.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from datetime import UTC, datetime, timedelta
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

        # One event per entry of the job's history, stamped with the entry's own time.
        history = shared_cell.client().get("/api/jobs/MES-1").json()["history"]
        await eventually(
            lambda: _count_is(mes.events, "MES-1", len(history)), 5, "an event per entry", 0.05
        )
        for event, entry in zip(_events_of(mes.events, "MES-1"), history, strict=True):
            assert abs(_utc(event.Time) - _utc(entry["at"])) < timedelta(microseconds=2), entry

        cleared = await mes.control_call("Clear", "MES-1")
        assert cleared.StatusCode.is_good() and return_status(cleared) == RS_OK
        await eventually(lambda: _gone(mes, "MES-1"), 5, "MES-1 removed")
        await eventually(lambda: _removal_seen(mes.events, "MES-1"), 5, "the removal event", 0.05)

        assert _top_states(mes.events, "MES-1") == [
            "NotAllowedToStart",
            "AllowedToStart",
            "Running",
            "Ended",
            "EndState",  # the removal: gone from the system, not Ended a second time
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


def _events_of(events: list[Any], job_id: str) -> list[Any]:
    return [e for e in events if e.JobOrder is not None and e.JobOrder.JobOrderID == job_id]


async def _count_is(events: list[Any], job_id: str, count: int) -> bool:
    return len(_events_of(events, job_id)) == count


def _utc(moment: datetime | str) -> datetime:
    if isinstance(moment, str):
        moment = datetime.fromisoformat(moment.replace("Z", "+00:00"))
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def _removal_probe(mes: Mes, job_id: str) -> Callable[[], Awaitable[bool]]:
    return lambda: _removal_seen(mes.events, job_id)


async def _cancel_when_listed(mes: Mes, job_id: str) -> None:
    """Leave no job behind after an attempt that went wrong: a late Store still lands."""
    await asyncio.sleep(1.0)
    if await mes.state_of(job_id) is not None:
        assert return_status(await mes.control_call("Cancel", job_id)) == RS_OK


# Pairs of Store and Cancel checked; attempts at most (one is not counted when the Cancel
# overtakes the Store on its way in, or the jobs service answers one of them late).
QUICK_PAIRS = 3
QUICK_ATTEMPTS = 8
# The period at which the gateway used to poll the job list: two changes of a job closer than
# this showed as no event at all when the job was gone by the next poll.
OLD_POLL_PERIOD_MS = 250.0


async def test_a_job_stored_and_cancelled_at_once_shows_both_events_once_in_order(
    shared_cell: RunningCell,
) -> None:
    """A Store and a Cancel sent together on two sessions, neither waiting for the other's
    answer: the MES sees the Store and the removal, in order, each once, and the job is gone.

    How close the two changes were is read from the events: their Time is the jobs service's
    own time of each change. It cannot be held under 1 ms from outside: the jobs service makes
    the Store durable (SQLite WAL, synchronous=FULL) before it takes the Cancel, and an fsync
    on the test machine takes 1.5 ms at the median, so the pairs land 1.3 to 6 ms apart. The
    test asserts the gap is under the old poll period, which is the case that lost events, and
    prints it; the stream itself has no timing in it, and tests/gateways/mes/test_jobfeed.py
    shows a pair one microsecond apart.
    """
    async with connect(shared_cell, events=True) as mes, connect(shared_cell) as second:
        store_method = (await mes.method(mes.control, "Store")).nodeid
        cancel_method = (await second.method(second.control, "Cancel")).nodeid
        gaps_ms: list[float] = []
        for attempt in range(QUICK_ATTEMPTS):
            if len(gaps_ms) == QUICK_PAIRS:
                break
            job_id = f"QUICK-{attempt}"
            store = ua.CallMethodRequest(
                ObjectId=mes.control.nodeid,
                MethodId=store_method,
                InputArguments=[ua.Variant(job_order(job_id)), comments()],
            )
            cancel = ua.CallMethodRequest(
                ObjectId=second.control.nodeid,
                MethodId=cancel_method,
                InputArguments=[ua.Variant(job_id), comments("at once")],
            )
            storing = asyncio.ensure_future(mes.client.uaclient.call([store]))
            cancelling = asyncio.ensure_future(second.client.uaclient.call([cancel]))
            stored, cancelled = (await storing)[0], (await cancelling)[0]
            if return_status(stored) != RS_OK or return_status(cancelled) != RS_OK:
                bits = (return_status(stored), return_status(cancelled))
                print(f"{job_id} not counted: Store {bits[0]:#x}, Cancel {bits[1]:#x}")
                await _cancel_when_listed(mes, job_id)
                continue

            await eventually(_removal_probe(mes, job_id), 5, f"{job_id} removed", 0.02)
            await asyncio.sleep(0.5)  # time for a duplicate to show, were there one
            seen = _events_of(mes.events, job_id)
            assert [e.Message.Text for e in seen] == [
                f"{job_id} -> NotAllowedToStart (stored)",
                f"{job_id} removed from the job order list (at once)",
            ]
            assert [e.JobState[0].StateText.Text for e in seen] == ["NotAllowedToStart", "EndState"]
            assert await mes.state_of(job_id) is None
            gap_ms = (seen[1].Time - seen[0].Time).total_seconds() * 1000
            assert 0 <= gap_ms < OLD_POLL_PERIOD_MS, f"{job_id}: {gap_ms} ms apart"
            gaps_ms.append(gap_ms)
        print(f"Store to Cancel in the jobs service: {[round(g, 2) for g in gaps_ms]} ms")
        assert len(gaps_ms) == QUICK_PAIRS, f"only {len(gaps_ms)} pairs in {QUICK_ATTEMPTS} tries"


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

        await asyncio.sleep(0.6)  # time for a change to show, were there one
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
        # Answered once the client's request timeout (4 s, less a margin) ran out: "unable to
        # accept", the spec's bit alone. Once the jobs service runs again it stores the job,
        # and the gateway withdraws it: the MES was told it was not stored.
        assert answer.StatusCode.name == "Uncertain"
        assert return_status(answer) == 1 << 4
        await eventually(
            lambda: _withdrawn(shared_cell, "LATE-1"), 15, "LATE-1 withdrawn", interval_s=0.2
        )
        assert await mes.state_of("LATE-1") is None


async def _withdrawn(cell: RunningCell, job_id: str) -> bool:
    return f"Store {job_id} for mes: stored after the MES was told it was not; cancelled" in (
        cell.log_path.read_text()
    )


async def _stored(mes: Mes, job_id: str) -> None:
    """Store a job order; an answer late for a loaded machine is good once the job is listed."""
    bits = return_status(await mes.store(job_order(job_id)))
    assert bits == RS_OK, f"{job_id}: {bits:#x}"
    await eventually(lambda: _is(mes, job_id, "NotAllowedToStart"), 10, f"{job_id} listed")


async def _until_done(mes: Mes, name: str, job_id: str) -> int:
    """Call `name` until the jobs service takes it (it may be coming back after a restart);
    the ReturnStatus of the last answer (unknown id: a call answered late took effect)."""
    deadline = time.monotonic() + 20
    while True:
        bits = return_status(await mes.control_call(name, job_id))
        if bits in (RS_OK, RS_UNKNOWN_ID) or time.monotonic() > deadline:
            return bits
        await asyncio.sleep(0.1)


async def test_after_a_restart_of_the_jobs_service_events_go_on_without_repeats(
    shared_cell: RunningCell,
) -> None:
    """SIGKILL the jobs service: its grants are revoked and granted afresh, the gateway
    subscribes again and relists. A job stored before goes on with its removal only (its Store
    is not sent again), and a job stored and cancelled afterwards shows both events."""
    import os
    import signal

    def jobs_service() -> dict[str, Any]:
        return dict(shared_cell.run_info()["services"]["jobs"])  # type: ignore[call-overload]

    async with connect(shared_cell, events=True) as mes:
        await _stored(mes, "RESTART-1")
        before = jobs_service()
        os.kill(int(before["pid"]), signal.SIGKILL)

        async def back() -> bool:
            now = jobs_service()
            return bool(now["generation"] > before["generation"] and now["up"])

        await eventually(back, 30, "the jobs service back")
        assert await _until_done(mes, "Cancel", "RESTART-1") in (RS_OK, RS_UNKNOWN_ID)
        await eventually(_removal_probe(mes, "RESTART-1"), 5, "RESTART-1 removed", 0.02)

        await _stored(mes, "RESTART-2")
        assert await _until_done(mes, "Cancel", "RESTART-2") in (RS_OK, RS_UNKNOWN_ID)
        await eventually(_removal_probe(mes, "RESTART-2"), 5, "RESTART-2 removed", 0.02)
        await asyncio.sleep(0.5)  # time for a duplicate to show, were there one

        first = [e.Message.Text for e in _events_of(mes.events, "RESTART-1")]
        assert first[0] == "RESTART-1 -> NotAllowedToStart (stored)"
        assert len(first) == 2 and first[1].startswith("RESTART-1 removed from the job order list")
        assert [e.Message.Text for e in _events_of(mes.events, "RESTART-2")] == [
            "RESTART-2 -> NotAllowedToStart (stored)",
            "RESTART-2 removed from the job order list (from the test)",
        ]
        assert await mes.state_of("RESTART-1") is None
