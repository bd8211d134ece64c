"""Signing refusals against the running approval service: each is clear and in the ledger."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import AsyncIterator
from typing import Any

import capnp
import pytest

from cell import Actor, Settings, schema
from cell._approvalcaps import ApprovalDeskClient, ApprovalRequestsClient
from cell._approvaltypes import ApprovalAction, ApprovalRequest, Signature
from cell._launcher import Launcher
from cell.audit import ledger_paths, search

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
async def short_expiry_launcher(sim_settings: Settings) -> AsyncIterator[Launcher]:
    """A simulated cell whose approval requests expire after one second."""
    settings = dataclasses.replace(sim_settings, approval_expiry_s=1)
    async with capnp.kj_loop(), Launcher(settings) as launcher:
        yield launcher


async def _clients(launcher: Launcher) -> tuple[ApprovalRequestsClient, ApprovalDeskClient]:
    requests = await launcher._wrap_grant("jobs", "approvalRequests")
    desk = await launcher._wrap_grant("web", "approvalDesk")
    return (
        ApprovalRequestsClient(schema.approval.ApprovalRequests._new_client(requests)),
        ApprovalDeskClient(schema.approval.ApprovalDesk._new_client(desk)),
    )


def _request(job: str) -> ApprovalRequest:
    return ApprovalRequest(
        action=ApprovalAction.RUN_PROGRAM,
        job_order_id=job,
        program=2,
        runs=1,
        requester=Actor("jobs", "op1", "test"),
        via="web",
    )


async def test_expired_mes_and_viewer_signatures_are_refused_and_recorded(
    short_expiry_launcher: Launcher,
) -> None:
    requests, desk = await _clients(short_expiry_launcher)
    fresh = await requests.ask(_request("R-1"))
    assert fresh.accepted, fresh.reason
    by_mes = await desk.sign(fresh.approval_id, Signature("mes", "mes-sim", "approve"))
    by_viewer = await desk.sign(fresh.approval_id, Signature("viewer", "viewer-sim", "approve"))
    assert not by_mes.accepted and not by_viewer.accepted
    assert "mes" in by_mes.reason.lower() or "role" in by_mes.reason.lower()
    assert "viewer" in by_viewer.reason.lower() or "role" in by_viewer.reason.lower()

    stale = await requests.ask(_request("R-2"))
    assert stale.accepted
    await asyncio.sleep(1.5)
    late = await desk.sign(stale.approval_id, Signature("op2", "op2-sim", "approve"))
    assert not late.accepted
    assert "expired" in late.reason.lower()

    records: list[Any] = search(
        ledger_paths(short_expiry_launcher._settings.state_dir).db, limit=10_000
    )
    refused = [(r.person, r.approval_id) for r in records if r.action == "approval.sign_refused"]
    assert ("mes", fresh.approval_id) in refused
    assert ("viewer", fresh.approval_id) in refused
    assert ("op2", stale.approval_id) in refused
    assert any(
        r.action == "approval.expired" and r.approval_id == stale.approval_id for r in records
    )
    assert all(
        r.safety_revision >= 0 and r.cell_mode for r in records if r.action == "approval.request"
    )
