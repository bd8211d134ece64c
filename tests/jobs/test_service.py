"""The jobs service in a real cell: launcher, mock PLC, gateway, approval and audit processes.

A job is stored through the web's JobOrders grant, approved by a second person at the desk, runs
on the mock PLC, is counted from its real cycle counters and ends successful; a safety trip
suspends a running job; job orders survive a kill of the jobs process.
"""

from __future__ import annotations

import asyncio
import os
import signal
import time
from collections.abc import Callable
from typing import Any

import pytest

from cell import (
    ApprovalDeskClient,
    CapabilityError,
    JobOrdersClient,
    JobResultsClient,
    Signature,
    schema,
)
from cell._jobtypes import JobOrder, JobResult, JobState, JobStatus, JobSubstate, Transition
from cell._launcher import Launcher
from cell.audit import ledger_paths, search
from jobs import store_path
from tests.identity_support import logged_in
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(120)

SUP1 = Signature(username="sup1", password="sup1-sim", meaning="approve", terminal="test")


async def _cap(launcher: Launcher, holder: str, capability: str) -> Any:
    await launcher.wait_up("jobs", 30)
    wrapper = await launcher._wrap_grant(holder, capability, wait=True)
    return schema.CAPABILITY_INTERFACES[capability]._new_client(wrapper)


async def _until(
    read: Callable[[], Any], check: Callable[[Any], bool], what: str, timeout_s: float = 20
) -> Any:
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        try:
            last = await read()
        except CapabilityError:
            last = None  # the service is being restarted
        if last is not None and check(last):
            return last
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; last: {last!r}")


async def _approve(desk: ApprovalDeskClient, approval_id: str) -> None:
    decision = await desk.sign(approval_id, SUP1)
    assert decision.accepted, decision.reason


async def test_a_job_is_approved_runs_on_the_plc_and_ends_successful(launcher: Launcher) -> None:
    orders = JobOrdersClient(await _cap(launcher, "web", "jobOrders"))
    results = JobResultsClient(await _cap(launcher, "gateways.mes", "jobResults"))
    desk = ApprovalDeskClient(await _cap(launcher, "web", "approvalDesk"))
    job = JobOrder(job_order_id="IT-1", program=1, runs_planned=2, name="integration")
    op1 = await logged_in(launcher)

    assert (await orders.submit(op1, job, start=True)).ok
    waiting: JobStatus = await _until(
        lambda: orders.get("IT-1"), lambda j: bool(j.approval_id), "an approval request"
    )
    assert (waiting.state, waiting.substate) == (JobState.ALLOWED_TO_START, JobSubstate.WAITING)
    pending = await desk.pending()
    assert [r.approval_id for r in pending] == [waiting.approval_id]
    assert (pending[0].request.requester.person, pending[0].request.via) == ("op1", "web")

    await _approve(desk, waiting.approval_id)
    await _until(lambda: orders.get("IT-1"), lambda j: j.state is JobState.RUNNING, "Running")
    ended: JobStatus = await _until(
        lambda: results.results("IT-1"), lambda j: j.state is JobState.ENDED, "Ended", 30
    )
    assert ended.result is JobResult.SUCCESSFUL
    assert ended.runs_completed == 2
    assert ended.parts_good + ended.parts_bad == 2  # pick-and-place: one part a cycle
    assert await results.ended(ended.started_at_ns) == [ended]

    # The jobs service writes its ledger entries from a queue after the state change, so the
    # last one may land a moment after the job reads Ended.
    wanted = {"job.store_and_start", "job.approval_requested", "job.running", "job.completed"}
    deadline = time.monotonic() + 5.0
    while True:
        records = search(ledger_paths(launcher._settings.state_dir).db, source="jobs", limit=100)
        actions = {r.action for r in records if r.parameters.get("job_order_id") == "IT-1"}
        if wanted <= actions or time.monotonic() > deadline:
            break
        await asyncio.sleep(0.05)
    assert wanted <= actions


async def test_a_safety_trip_suspends_a_running_job(launcher: Launcher, mock_plc: MockPlc) -> None:
    orders = JobOrdersClient(await _cap(launcher, "web", "jobOrders"))
    desk = ApprovalDeskClient(await _cap(launcher, "web", "approvalDesk"))
    job = JobOrder(job_order_id="IT-2", program=5, runs_planned=50)
    op1 = await logged_in(launcher)
    assert (await orders.submit(op1, job, start=True)).ok
    waiting = await _until(lambda: orders.get("IT-2"), lambda j: bool(j.approval_id), "approval")
    await _approve(desk, waiting.approval_id)
    await _until(lambda: orders.get("IT-2"), lambda j: j.state is JobState.RUNNING, "Running")

    mock_plc.inject("estop")
    suspended: JobStatus = await _until(
        lambda: orders.get("IT-2"), lambda j: j.substate is JobSubstate.SUSPENDED, "Suspended"
    )
    assert suspended.state is JobState.INTERRUPTED
    assert "Emergency stop" in suspended.history[-1].reason
    mock_plc.clear(everything=True)
    assert (await orders.control(op1, "IT-2", Transition.STOP, "test over")).ok
    stopped = await orders.get("IT-2")
    assert stopped is not None and stopped.result is JobResult.UNSUCCESSFUL


async def test_job_orders_survive_a_kill_of_the_jobs_process(launcher: Launcher) -> None:
    orders = JobOrdersClient(await _cap(launcher, "web", "jobOrders"))
    job = JobOrder(job_order_id="IT-3", program=2, runs_planned=5, priority=3)
    op1 = await logged_in(launcher)
    assert (await orders.submit(op1, job, start=False)).ok
    before = await orders.get("IT-3")
    first_pid = launcher.statistics()["services"]["jobs"]["pid"]  # type: ignore[index]

    os.kill(first_pid, signal.SIGKILL)
    await asyncio.sleep(0.5)
    await launcher.wait_up("jobs", 30)
    fresh = JobOrdersClient(await _cap(launcher, "web", "jobOrders"))
    after = await _until(lambda: fresh.get("IT-3"), lambda j: True, "the job after restart")
    assert after == before
    assert store_path(launcher._settings.state_dir).exists()
