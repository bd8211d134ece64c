"""Failures answer in the console's one JSON shape: a service that is down is a 503 that says
which one, and nothing, not even an unexpected bug, shows a traceback."""

from __future__ import annotations

from collections.abc import AsyncIterator

import httpx
import pytest
from fastapi import FastAPI

from cell import CapabilityRevoked
from tests.web.web_support import LoggedIn, Services, approval_record


@pytest.mark.parametrize(
    ("method", "path", "body", "service"),
    [
        ("GET", "/api/jobs", None, "jobs"),
        ("GET", "/api/jobs/J1", None, "jobs"),
        ("POST", "/api/jobs", {"id": "J1", "program": 1, "runs_planned": 1}, "jobs"),
        ("POST", "/api/jobs/J1/start", None, "jobs"),
        ("GET", "/api/approvals", None, "approval"),
        ("POST", "/api/approvals/A1/approve", {"password": "op1-sim"}, "approval"),
        ("GET", "/api/leases", None, "approval"),
    ],
)
async def test_a_service_that_is_down_is_a_503_naming_it(
    operator: LoggedIn,
    services: Services,
    method: str,
    path: str,
    body: object,
    service: str,
) -> None:
    await operator.take_seat()
    services.jobs.down = True
    services.desk.down = True

    response = await operator.client.request(
        method, path, json=body, headers={"X-CSRF-Token": operator.csrf}
    )

    assert response.status_code == 503
    assert response.headers["content-type"] == "application/json"
    assert response.json() == {"error": f"the {service} service is unavailable, try again"}


async def test_identity_down_is_a_503_on_every_guarded_route(
    operator: LoggedIn, services: Services
) -> None:
    services.identity.down = True

    for path in ("/api/status", "/api/jobs", "/api/session", "/"):
        response = await operator.get(path)
        assert response.status_code == 503, path
        assert response.json() == {"error": "the identity service is unavailable, try again"}
    assert services.jobs.calls == []


async def test_a_revoked_capability_is_a_503_too(
    operator: LoggedIn, services: Services, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def revoked(*_: object) -> object:
        raise CapabilityRevoked("capability revoked: the approval service restarted")

    services.desk.records["A1"] = approval_record("A1")
    monkeypatch.setattr(services.desk, "pending", revoked)

    response = await operator.get("/api/approvals")

    assert response.status_code == 503
    assert "Traceback" not in response.text
    assert "revoked" not in response.text


async def test_an_unknown_route_is_a_json_404(operator: LoggedIn) -> None:
    response = await operator.get("/api/nothing-here")

    assert response.status_code == 404
    assert response.json() == {"error": "Not Found"}


async def test_a_chunked_body_is_cut_off_at_the_limit(
    operator: LoggedIn, services: Services
) -> None:
    async def chunks() -> AsyncIterator[bytes]:
        yield b'{"id": "J1", "program": 1, "runs_planned": 1, "name": "'
        for _ in range(100):
            yield b"n" * 1024
        yield b'"}'

    response = await operator.client.post(
        "/api/jobs",
        content=chunks(),
        headers={"X-CSRF-Token": operator.csrf, "Content-Type": "application/json"},
    )

    assert response.status_code == 413
    assert response.json() == {"error": "the request body is larger than 65536 bytes"}
    assert services.jobs.calls == []


async def test_a_body_that_is_not_utf8_is_a_422_like_any_body_that_is_not_json(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.client.post(
        "/api/jobs",
        content=b'{"id": "J\xff1", "program": 1, "runs_planned": 1}',
        headers={"X-CSRF-Token": operator.csrf, "Content-Type": "application/json"},
    )

    assert response.status_code == 422
    assert response.json() == {"error": "the body is not valid JSON", "field": None}
    assert services.jobs.calls == []


async def test_an_unexpected_failure_is_a_json_500_without_a_traceback(
    app: FastAPI, services: Services, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def broken(*_: object) -> object:
        raise KeyError("a bug in the console")

    monkeypatch.setattr(services.jobs, "list", broken)
    transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
    async with httpx.AsyncClient(transport=transport, base_url="http://console") as client:
        login = await client.post(
            "/api/session", json={"username": "viewer", "password": "viewer-sim"}
        )
        assert login.status_code == 200
        response = await client.get("/api/jobs")

    assert response.status_code == 500
    assert response.json() == {"error": "the console failed to answer; the failure is in its log"}
    assert "KeyError" not in response.text
