"""Asking for a drive command through JobOrders over real Cap'n Proto: the request reaches the
approval service with its drive named, an unknown drive or action is refused in words, and the
approval service's refusal comes back as a value."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Coroutine
from typing import Any

import capnp
import pytest

from cell import (
    Actor,
    AuditEntryDraft,
    DriveAction,
    HolderBinding,
    JobOrdersClient,
    JobOrdersServer,
    schema,
)
from cell._approvaltypes import ApprovalAction
from cell._jobtypes import Refusal
from tests.jobs.conftest import OPERATOR, Harness

pytestmark = pytest.mark.timeout(10)


class _Tasks:
    def create_task(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        return asyncio.ensure_future(coro)


@pytest.fixture
async def web(harness: Harness) -> AsyncIterator[JobOrdersClient]:
    """JobOrders as granted to the web, served by the harness's control through capnp."""

    async def record(draft: AuditEntryDraft) -> int:
        return 1

    async with capnp.kj_loop():
        server = JobOrdersServer(
            harness.control, _Tasks(), HolderBinding("jobOrders", "web", record)
        )
        yield JobOrdersClient(schema.jobs.JobOrders._new_client(server))


@pytest.mark.parametrize(
    ("action", "approval_action"),
    [
        (DriveAction.ENABLE, ApprovalAction.DRIVE_ENABLE),
        (DriveAction.DISABLE, ApprovalAction.DRIVE_DISABLE),
        (DriveAction.FAULT_RESET, ApprovalAction.DRIVE_FAULT_RESET),
    ],
)
async def test_a_drive_action_is_asked_with_its_drive_named(
    web: JobOrdersClient,
    harness: Harness,
    action: DriveAction,
    approval_action: ApprovalAction,
) -> None:
    result, approval_id = await web.request_drive_action(OPERATOR, action, "conveyor")
    assert result.ok, result.detail
    assert approval_id == "A-1"
    assert "drive conveyor" in result.detail and "A-1" in result.detail
    (asked,) = harness.approvals.requests
    assert asked.action is approval_action
    assert asked.parameters == {"drive": "conveyor"}
    assert asked.drive == "conveyor"
    assert (asked.program, asked.runs, asked.via) == (0, 1, "web")
    assert asked.requester.person == OPERATOR.person


async def test_an_unknown_drive_is_refused_naming_the_cells_drives(
    web: JobOrdersClient, harness: Harness
) -> None:
    result, approval_id = await web.request_drive_action(OPERATOR, DriveAction.ENABLE, "spindle")
    assert (result.refusal, result.field_name, approval_id) == (
        Refusal.INVALID_REQUEST,
        "drive",
        "",
    )
    assert result.detail == "'spindle' is not one of the cell's drives (conveyor, gripper)"
    huge, _ = await web.request_drive_action(OPERATOR, DriveAction.ENABLE, "x" * 60)
    assert huge.refusal is Refusal.INVALID_REQUEST and len(huge.detail) < 120
    assert harness.approvals.requests == []


async def test_the_client_refuses_what_is_no_drive_action_without_calling(
    web: JobOrdersClient, harness: Harness
) -> None:
    not_action, _ = await web.request_drive_action(OPERATOR, "enable", "conveyor")  # type: ignore[arg-type]
    assert (not_action.refusal, not_action.field_name) == (Refusal.INVALID_REQUEST, "action")
    empty, _ = await web.request_drive_action(OPERATOR, DriveAction.ENABLE, "")
    assert (empty.refusal, empty.field_name) == (Refusal.INVALID_REQUEST, "drive")
    assert harness.approvals.requests == []


async def test_an_unknown_action_on_the_wire_is_refused_in_words(
    web: JobOrdersClient, harness: Harness
) -> None:
    # What a client written against the schema alone could send.
    request = web._cap.requestDriveAction_request()
    request.actor.service = "web"
    request.actor.person = "olga"
    request.action = "explode"
    request.drive = "conveyor"
    response = await request.send()
    assert str(response.result.refusal) == "invalidRequest"
    assert str(response.result.fieldName) == "action"
    assert (
        str(response.result.detail)
        == "unknown drive action 'explode' (one of enable, disable, fault_reset)"
    )
    assert response.approvalId == ""
    assert harness.approvals.requests == []


async def test_the_approval_services_refusal_comes_back_in_its_words(
    web: JobOrdersClient, harness: Harness
) -> None:
    harness.approvals.refuse_with = "drive gripper heartbeat lost"
    result, approval_id = await web.request_drive_action(OPERATOR, DriveAction.ENABLE, "gripper")
    assert (result.refusal, result.detail, approval_id) == (
        Refusal.UNABLE_TO_ACCEPT,
        "drive gripper heartbeat lost",
        "",
    )


async def test_a_call_naming_another_service_is_refused(
    web: JobOrdersClient, harness: Harness
) -> None:
    mes = Actor(service="gateways.mes", person="olga", terminal="t")
    result, approval_id = await web.request_drive_action(mes, DriveAction.ENABLE, "conveyor")
    assert result.refusal is Refusal.INVALID_REQUEST and approval_id == ""
    assert harness.approvals.requests == []
