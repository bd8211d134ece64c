"""`POST /api/cell/fault-reset`: an operator asks, nobody resets anything from here."""

from __future__ import annotations

from tests.web.web_support import LoggedIn, Services


async def test_an_operator_asks_for_a_fault_reset_and_gets_the_approval_to_sign(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.post("/api/cell/fault-reset")
    assert response.status_code == 202, response.text
    assert response.json() == {"approval_id": "A-reset", "detail": "fault reset asked (A-reset)"}
    [call] = services.jobs.called("request_fault_reset")
    assert call.args[0].person == "op1" and call.args[0].service == "web"


async def test_a_refused_request_says_why(operator: LoggedIn, services: Services) -> None:
    services.jobs.fault_reset_refusal = "the robot reports no fault to reset"
    response = await operator.post("/api/cell/fault-reset")
    assert response.status_code == 409
    assert response.json()["error"] == "the robot reports no fault to reset"


async def test_a_viewer_may_not_ask(viewer: LoggedIn, services: Services) -> None:
    response = await viewer.post("/api/cell/fault-reset")
    assert response.status_code == 403
    assert services.jobs.called("request_fault_reset") == []
