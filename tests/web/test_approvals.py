"""`/api/approvals` and `/api/leases`: the queue with safety then and now, and signing as the
person of the session, whose password the approval service checks again."""

from __future__ import annotations

import dataclasses

import httpx
import pytest

from cell._approvaltypes import ApprovalState, Signature
from tests.web.web_support import (
    Feeds,
    LoggedIn,
    Services,
    approval_record,
    estop_snapshot,
    lease_info,
    log_in,
)


@pytest.fixture(autouse=True)
def _a_pending_request(services: Services) -> None:
    # Asked for by op2 over the MES while the cell was safe; op1 is a different person.
    services.desk.records["A1"] = approval_record("A1", requester="op2", via="mes")


async def test_the_queue_shows_safety_then_and_now(
    viewer: LoggedIn, feeds: Feeds, services: Services
) -> None:
    await feeds.safety.publish(estop_snapshot(revision=9))
    services.desk.records["A2"] = approval_record("A2", state=ApprovalState.REJECTED)

    response = await viewer.get("/api/approvals?state=pending")

    assert response.status_code == 200
    (item,) = response.json()
    assert {
        "id": item["id"],
        "action": item["action"],
        "job_id": item["job_id"],
        "program": item["program"],
        "runs": item["runs"],
        "requested_by": item["requested_by"],
        "requested_via": item["requested_via"],
        "requested_at": item["requested_at"],
        "expires_at": item["expires_at"],
    } == {
        "id": "A1",
        "action": "run_program",
        "job_id": "J1",
        "program": 3,
        "runs": 10,
        "requested_by": "op2",
        "requested_via": "mes",
        "requested_at": "2023-11-14T22:13:20Z",
        "expires_at": "2023-11-14T22:23:20Z",
    }
    assert item["safety_then"] == {"ok": True, "reasons": [], "revision": 4}
    assert item["safety_now"] == {
        "ok": False,
        "reasons": ["estop", "safety_reset_required", "safe_outputs_off"],
        "revision": 9,
    }
    assert item["state"] == "pending"


async def test_pending_is_the_only_list(viewer: LoggedIn) -> None:
    assert (await viewer.get("/api/approvals")).status_code == 200
    response = await viewer.get("/api/approvals?state=approved")

    assert response.status_code == 422
    assert response.json()["field"] == "state"


async def test_one_request_reads_in_any_state(viewer: LoggedIn, services: Services) -> None:
    services.desk.records["A2"] = approval_record("A2", state=ApprovalState.EXPIRED)

    assert (await viewer.get("/api/approvals/A2")).json()["state"] == "expired"
    missing = await viewer.get("/api/approvals/nope")
    assert missing.status_code == 404
    assert missing.json() == {"error": "no approval request 'nope'"}


async def test_approve_relays_the_sessions_user_and_ignores_one_in_the_body(
    operator: LoggedIn, services: Services
) -> None:
    await operator.take_seat()
    response = await operator.post(
        "/api/approvals/A1/approve",
        {"password": "op1-sim", "comment": "checked the fixture", "username": "admin"},
    )

    assert response.status_code == 200
    assert response.json()["state"] == "approved"
    assert response.json()["decided_by"] == "op1"
    (signature,) = services.desk.signatures
    assert signature == Signature(
        username="op1",
        password="op1-sim",
        meaning="approve",
        comment="checked the fixture",
        terminal=signature.terminal,
    )
    assert signature.terminal.startswith("127.0.0.1#")


async def test_a_wrong_password_is_403_with_the_reason(
    operator: LoggedIn, services: Services
) -> None:
    await operator.take_seat()
    response = await operator.post("/api/approvals/A1/approve", {"password": "admin-sim"})

    assert response.status_code == 403
    assert response.json() == {"error": "wrong password"}
    assert services.desk.records["A1"].state is ApprovalState.PENDING


async def test_four_eyes_is_403(client: httpx.AsyncClient, services: Services) -> None:
    requester = await (await log_in(client, "op2")).take_seat()

    response = await requester.post("/api/approvals/A1/approve", {"password": "op2-sim"})

    assert response.status_code == 403
    assert "four-eyes" in response.json()["error"]


async def test_a_request_no_longer_pending_is_409(operator: LoggedIn, services: Services) -> None:
    services.desk.records["A1"] = dataclasses.replace(
        services.desk.records["A1"], state=ApprovalState.EXPIRED
    )

    await operator.take_seat()
    response = await operator.post("/api/approvals/A1/approve", {"password": "op1-sim"})

    assert response.status_code == 409
    assert response.json() == {"error": "the request is expired", "state": "expired"}


async def test_signing_an_unknown_request_is_404(operator: LoggedIn) -> None:
    await operator.take_seat()
    response = await operator.post("/api/approvals/A9/approve", {"password": "op1-sim"})

    assert response.status_code == 404


async def test_reject_needs_a_comment(operator: LoggedIn, services: Services) -> None:
    for body in ({"password": "op1-sim"}, {"password": "op1-sim", "comment": "   "}):
        response = await operator.post("/api/approvals/A1/reject", body)
        assert response.status_code == 422, body
        assert response.json()["field"] == "comment"
    assert services.desk.called("sign") == []

    response = await operator.post(
        "/api/approvals/A1/reject", {"password": "op1-sim", "comment": " wrong fixture "}
    )
    assert response.status_code == 200
    assert response.json()["state"] == "rejected"
    assert services.desk.signatures[0].meaning == "reject"
    assert services.desk.signatures[0].comment == "wrong fixture"


async def test_a_signature_needs_a_password(operator: LoggedIn, services: Services) -> None:
    await operator.take_seat()
    for body in ({}, {"password": ""}, {"password": 1234}):
        response = await operator.post("/api/approvals/A1/approve", body)
        assert response.status_code == 422, body
        assert response.json()["field"] == "password"
    assert services.desk.called("sign") == []


async def test_leases_list_and_a_supervisor_revokes_one(
    supervisor: LoggedIn, services: Services
) -> None:
    services.desk.lease_list["L1"] = lease_info("L1")

    listed = (await supervisor.get("/api/leases")).json()
    assert listed == [
        {
            "id": "L1",
            "approval_id": "A0",
            "program": 3,
            "cycles_allowed": 10,
            "expires_at": "2023-11-14T22:23:20Z",
            "holder": "jobs",
            "held": False,
            "cycles_done": 0,
        }
    ]

    response = await supervisor.post(
        "/api/leases/L1/revoke", {"password": "sup1-sim", "comment": "gripper slipping"}
    )

    assert response.status_code == 200
    assert response.json() == {"id": "L1", "revoked": True, "reason": "revoked"}
    (signature,) = services.desk.signatures
    assert (signature.username, signature.meaning) == ("sup1", "revoke")
    assert signature.comment == "gripper slipping"


async def test_revoking_needs_the_right_password_a_reason_and_a_lease(
    supervisor: LoggedIn, services: Services
) -> None:
    services.desk.lease_list["L1"] = lease_info("L1")

    no_reason = await supervisor.post("/api/leases/L1/revoke", {"password": "sup1-sim"})
    assert no_reason.status_code == 422
    assert no_reason.json()["field"] == "comment"

    wrong = await supervisor.post(
        "/api/leases/L1/revoke", {"password": "nope", "comment": "stop it"}
    )
    assert wrong.status_code == 403
    assert wrong.json() == {"error": "wrong password"}

    missing = await supervisor.post(
        "/api/leases/L9/revoke", {"password": "sup1-sim", "comment": "stop it"}
    )
    assert missing.status_code == 404
    assert "L1" in services.desk.lease_list
