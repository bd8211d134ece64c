"""The approval service in the running cell: real processes, the real mock PLC over Modbus.

The test holds `approvalRequests` as the jobs row does and `approvalDesk` as the web row does,
through the launcher's wrappers, and reads the mock PLC's registers with a plain Modbus client.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import pytest

from cell import (
    Actor,
    ApprovalAction,
    ApprovalDeskClient,
    ApprovalRequest,
    ApprovalRequestsClient,
    ApprovalState,
    CapabilityError,
    CycleLeaseClient,
    LeaseState,
    Signature,
    schema,
)
from cell._launcher import Launcher
from cell.approval import INTERRUPTED
from cell.audit import LedgerRecord, ledger_paths, search, verify
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(params=["modbus", "opcua"])
def plc_protocol(request: pytest.FixtureRequest) -> str:
    """Every test here runs on both PLC links (the OPC UA one is the issue's must-hold)."""
    return str(request.param)


T = TypeVar("T")
ROBOT_MODE, ACTIVE_PROGRAM, CMD_SEQ, CYCLE_COUNT = 20, 22, 103, 27
RUNNING, IDLE = 3, 2
PROGRAM_2_CYCLE_S = 2.0  # mockplc/_cell.py PROGRAMS


async def _cap(launcher: Launcher, holder: str, capability: str) -> Any:
    wrapper = await launcher._wrap_grant(holder, capability)
    return schema.CAPABILITY_INTERFACES[capability]._new_client(wrapper)


async def _until(
    probe: Callable[[], Awaitable[T]], done: Callable[[T], bool], timeout_s: float, what: str
) -> T:
    deadline = time.monotonic() + timeout_s
    while True:
        value = await probe()
        if done(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(
                f"timed out after {timeout_s} s waiting for {what}; last {value!r}"
            )
        await asyncio.sleep(0.05)


async def _register(mock: MockPlc, address: int) -> int:
    return (await asyncio.to_thread(mock.registers, address, 1))[0]


async def _keep_alive(lease: CycleLeaseClient) -> None:
    # What the jobs service does while it holds a lease: a keep-alive three times a second.
    with contextlib.suppress(CapabilityError):
        alive = True
        while alive:
            await asyncio.sleep(0.3)
            alive = await lease.keep_alive()


async def _approved_lease(
    launcher: Launcher, job: str
) -> tuple[ApprovalDeskClient, str, CycleLeaseClient, asyncio.Task[None], float]:
    """op1 asks for program 2 x 3 runs; op1's own approval is refused; op2 approves."""
    requests = ApprovalRequestsClient(await _cap(launcher, "jobs", "approvalRequests"))
    desk = ApprovalDeskClient(await _cap(launcher, "web", "approvalDesk"))
    await _until(desk.pending_with_safety, lambda q: q.safety_now.ok, 15, "safety ok")
    asked = await requests.ask(
        ApprovalRequest(
            ApprovalAction.RUN_PROGRAM, job, 2, 3, Actor("jobs", "op1", "console-1"), "web"
        )
    )
    assert asked.accepted and asked.ticket is not None, asked.reason
    own = await desk.sign(asked.approval_id, Signature("op1", "op1-sim", "approve"))
    assert not own.accepted and own.reason.startswith("four-eyes"), own.reason
    signed_at = time.monotonic()
    decision = await desk.sign(
        asked.approval_id, Signature("op2", "op2-sim", "approve", "fixture checked", "console-2")
    )
    assert decision.accepted, decision.reason
    grant = await asked.ticket.lease()
    assert grant.granted and grant.lease is not None, grant.reason
    keeper = asyncio.ensure_future(_keep_alive(grant.lease))
    return desk, asked.approval_id, grant.lease, keeper, signed_at


def _ledger(launcher: Launcher, approval_id: str) -> list[LedgerRecord]:
    paths = ledger_paths(launcher._settings.state_dir)
    assert verify(paths.db, paths.key).ok
    return [r for r in search(paths.db, limit=10_000) if r.approval_id == approval_id]


async def test_an_approved_lease_runs_program_2_for_three_cycles_and_the_service_stops_it(
    launcher: Launcher, mock_plc: MockPlc
) -> None:
    desk, approval_id, lease, keeper, signed_at = await _approved_lease(launcher, "job-it-1")
    result = await lease.run()
    running_after_s = time.monotonic() - signed_at
    assert result.accepted, result.detail
    assert await _register(mock_plc, ROBOT_MODE) == RUNNING
    assert await _register(mock_plc, ACTIVE_PROGRAM) == 2
    assert (await lease.run()).outcome.value == "rejected_replayed"

    state: LeaseState = await _until(
        lease.state, lambda s: not s.alive, 3 * PROGRAM_2_CYCLE_S + 5, "the cycle limit"
    )
    assert state.reason == "cycle limit reached (3 cycles)" and state.cycles_done == 3
    await _until(lambda: _register(mock_plc, ROBOT_MODE), lambda m: m == IDLE, 3, "robot idle")
    assert await _register(mock_plc, CYCLE_COUNT) == 3
    record = await _until(
        lambda: desk.get(approval_id),
        lambda r: r is not None and r.state is ApprovalState.EXECUTED,
        2,
        "the approval to be settled",
    )
    assert record is not None and record.reason.endswith("after 3 of 3 cycles")
    await keeper

    entries = _ledger(launcher, approval_id)
    ours = [(r.action, r.person) for r in entries if r.source == "cell.approval"]
    assert ours == [
        ("approval.request", "op1"),
        ("approval.sign_refused", "op1"),
        ("approval.approve", "op2"),
        ("approval.lease_run", "op2"),
        ("approval.lease_died", "op2"),
        ("approval.executed", "op2"),
    ]
    assert entries[1].result == "four_eyes"
    gateway = [(r.action, r.result) for r in entries if r.source == "gateways.plc"]
    assert gateway == [
        ("cell.command.select_program", "dispatched"),
        ("cell.command.select_program", "accepted"),
        ("cell.command.start", "dispatched"),
        ("cell.command.start", "accepted"),
        ("cell.command.stop", "accepted"),
    ]
    assert all(r.person == "op2" for r in entries if r.source == "gateways.plc")
    print(f"approval signed to program running: {running_after_s * 1000:.0f} ms")


async def test_an_estop_mid_run_kills_the_lease_and_no_further_command_is_sent(
    launcher: Launcher, mock_plc: MockPlc
) -> None:
    _, approval_id, lease, keeper, _ = await _approved_lease(launcher, "job-it-2")
    assert (await lease.run()).accepted
    await _until(lambda: _register(mock_plc, ROBOT_MODE), lambda m: m == RUNNING, 3, "running")
    seq_before = await _register(mock_plc, CMD_SEQ)
    await asyncio.to_thread(mock_plc.inject, "estop")
    state = await _until(lease.state, lambda s: not s.alive, 3, "the lease to die")
    assert state.reason.startswith("safety trip (estop")
    for refused in (await lease.resume(), await lease.hold(), await lease.run()):
        assert not refused.accepted
    # Past the 1 s grace in which a still-running robot would be stopped: nothing was written.
    deadline = time.monotonic() + 1.5
    while time.monotonic() < deadline:
        assert await _register(mock_plc, CMD_SEQ) == seq_before
        await asyncio.sleep(0.1)
    assert await _register(mock_plc, ROBOT_MODE) != RUNNING
    await keeper
    died = [r for r in _ledger(launcher, approval_id) if r.action == "approval.lease_died"]
    assert len(died) == 1 and died[0].result == "safety_trip"
    assert died[0].parameters["stop_outcome"] == "not_sent"


async def test_a_killed_approval_service_never_reruns_its_approval_and_stops_the_cycle(
    launcher: Launcher, mock_plc: MockPlc
) -> None:
    _, approval_id, lease, keeper, _ = await _approved_lease(launcher, "job-it-3")
    assert (await lease.run()).accepted
    await _until(lambda: _register(mock_plc, ROBOT_MODE), lambda m: m == RUNNING, 3, "running")
    pid = launcher.statistics()["services"]["cell.approval"]["pid"]  # type: ignore[index]
    os.kill(pid, signal.SIGKILL)
    await keeper  # the lease is gone with its process
    await launcher.wait_up("cell.approval", 30)
    # The fresh instance stops the cycle the dead one left running, and fails the approval.
    await _until(lambda: _register(mock_plc, ROBOT_MODE), lambda m: m == IDLE, 10, "stopped")
    desk = ApprovalDeskClient(await _cap(launcher, "web", "approvalDesk"))
    record = await desk.get(approval_id)
    assert record is not None and record.state is ApprovalState.FAILED
    assert record.reason == INTERRUPTED
    entries = _ledger(launcher, approval_id)
    actions = [r.action for r in entries]
    assert actions.count("cell.command.start") == 2  # dispatched + accepted: once, never again
    assert "approval.abandoned" in actions
    paths = ledger_paths(launcher._settings.state_dir)
    assert search(paths.db, action_prefix="approval.restart_stop")[0].result == "accepted"
