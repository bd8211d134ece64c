"""`GET /api/status`, the page's first render, the security headers and the read-only routes."""

from __future__ import annotations

import dataclasses
import re
import secrets

import httpx
import pytest
from fastapi import FastAPI
from fastapi.routing import APIRoute, iter_route_contexts

from cell._types import CellMode, CellStatus, RobotMode, SafetyReason, SafetySnapshot, StopCause
from tests.web.web_support import (
    LINK_SINCE_ISO,
    Feeds,
    LoggedIn,
    Services,
    estop_snapshot,
    log_in,
    running_cell_status,
    safe_snapshot,
)
from web import create_app

NOT_SAFETY_NOTICE = (
    "This console is not a safety function. The safety PLC, the robot's safety controller and "
    "the hard-wired e-stop are the safety layer."
)


async def test_status_of_a_safe_running_cell(viewer: LoggedIn, feeds: Feeds) -> None:
    await feeds.safety.publish(safe_snapshot(revision=7))
    await feeds.cell.publish(running_cell_status(cycle_count=41))

    response = await viewer.get("/api/status")

    assert response.status_code == 200
    assert response.headers["content-type"] == "application/json"
    assert response.json() == {
        "safety": {
            "ok": True,
            "unknown": False,
            "reasons": [],
            "reason_texts": [],
            "revision": 7,
            "stop_cause": "none",
            "mode": "auto",
            "age_ms": 12,
            "detail": "",
        },
        "cell": {
            "robot_mode": "running",
            "program": 7,
            "cycle_count": 41,
            "parts_good": 40,
            "parts_bad": 1,
        },
        "link": {"up": True, "since": LINK_SINCE_ISO},
        "job": None,
        "confinement": None,
    }


async def test_status_of_an_estop_names_every_reason(viewer: LoggedIn, feeds: Feeds) -> None:
    await feeds.safety.publish(dataclasses.replace(estop_snapshot(revision=8), mode=CellMode.T1))
    await feeds.cell.publish(
        dataclasses.replace(
            running_cell_status(), robot_mode=RobotMode.SAFETY_STOP, active_program=0
        )
    )

    body = (await viewer.get("/api/status")).json()

    assert body["safety"] == {
        "ok": False,
        "unknown": False,
        "reasons": ["estop", "safety_reset_required", "safe_outputs_off"],
        "reason_texts": [
            "Emergency stop pressed",
            "Safety reset required (press the reset button at the cell)",
            "Safe outputs off (drive power removed)",
        ],
        "revision": 8,
        "stop_cause": "estop",
        "mode": "t1",
        "age_ms": 12,
        "detail": "",
    }
    assert body["cell"]["robot_mode"] == "safety_stop"
    assert body["cell"]["program"] == 0


async def test_the_age_is_the_live_age_and_grows_while_nothing_new_arrives(
    viewer: LoggedIn, feeds: Feeds, services: Services
) -> None:
    await services.clock.advance(1.0)
    checked = services.clock.monotonic_ns()
    await feeds.safety.publish(
        dataclasses.replace(safe_snapshot(revision=7), checked_at_mono_ns=checked)
    )
    assert (await viewer.get("/api/status")).json()["safety"]["age_ms"] == 12
    await services.clock.advance(0.3)
    assert (await viewer.get("/api/status")).json()["safety"]["age_ms"] == 312


async def test_a_console_without_current_safety_says_unknown_not_just_not_safe(
    viewer: LoggedIn, feeds: Feeds
) -> None:
    from cell._mirror import stream_lost

    await feeds.safety.publish(stream_lost(safe_snapshot(revision=7), 0, "nothing for 612 ms"))

    safety = (await viewer.get("/api/status")).json()["safety"]

    assert safety["ok"] is False and safety["unknown"] is True
    assert safety["reasons"] == ["safety_stream_lost"]
    assert safety["reason_texts"] == ["No current safety state from the PLC gateway"]
    assert safety["detail"] == "nothing for 612 ms"


async def test_link_down_shows_down_when_either_feed_says_so(
    viewer: LoggedIn, feeds: Feeds
) -> None:
    lost = SafetySnapshot.unknown("modbus://127.0.0.1:5020")
    await feeds.safety.publish(lost)

    body = (await viewer.get("/api/status")).json()

    # The cell feed still says up (it lags), but the safety feed knows the link is gone.
    assert body["link"] == {"up": False, "since": LINK_SINCE_ISO}
    assert body["safety"]["ok"] is False
    assert body["safety"]["reasons"] == ["link_down"]
    assert body["safety"]["stop_cause"] == "unknown"
    assert body["safety"]["mode"] == "unknown"


async def test_nothing_read_yet_gives_no_link_time(viewer: LoggedIn, feeds: Feeds) -> None:
    await feeds.safety.publish(SafetySnapshot.unknown("modbus://127.0.0.1:5020"))
    await feeds.cell.publish(CellStatus.unknown())

    body = (await viewer.get("/api/status")).json()

    assert body["link"] == {"up": False, "since": None}
    assert body["cell"]["robot_mode"] == "disconnected"


async def test_every_enum_value_has_a_name_the_api_can_return(
    viewer: LoggedIn, feeds: Feeds
) -> None:
    for reason, cause in zip(list(SafetyReason), [*StopCause] * 3, strict=False):
        snapshot = dataclasses.replace(estop_snapshot(), reasons=(reason,), stop_cause=cause)
        await feeds.safety.publish(snapshot)
        body = (await viewer.get("/api/status")).json()
        assert body["safety"]["reasons"] == [reason.value]
        assert body["safety"]["reason_texts"] == [reason.text]
        assert body["safety"]["stop_cause"] == cause.value


async def test_openapi_describes_status_and_docs_pages_are_off(client: httpx.AsyncClient) -> None:
    schema = (await client.get("/openapi.json")).json()

    status_schema = schema["paths"]["/api/status"]["get"]["responses"]["200"]["content"]
    assert status_schema["application/json"]["schema"] == {"$ref": "#/components/schemas/StatusOut"}
    assert set(schema["components"]["schemas"]["StatusOut"]["properties"]) == {
        "safety",
        "cell",
        "confinement",
        "link",
        "job",
    }
    assert "/api/events" in schema["paths"]
    # Swagger UI and ReDoc load scripts from a CDN, which the CSP would block anyway.
    assert (await client.get("/docs")).status_code == 404
    assert (await client.get("/redoc")).status_code == 404


@pytest.mark.parametrize(
    "path", ["/", "/login", "/api/status", "/static/status.js", "/no-such-page"]
)
@pytest.mark.parametrize("logged_in", [False, True])
async def test_security_headers_on_every_response(
    client: httpx.AsyncClient, path: str, logged_in: bool
) -> None:
    if logged_in:
        await log_in(client, "viewer")
    response = await client.get(path)

    assert response.headers["content-security-policy"] == (
        "default-src 'self'; script-src 'self'; style-src 'self'; object-src 'none'; "
        "base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
    )
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["referrer-policy"] == "no-referrer"
    assert response.headers["x-frame-options"] == "DENY"


async def test_live_state_is_never_cached(viewer: LoggedIn) -> None:
    assert (await viewer.get("/api/status")).headers["cache-control"] == "no-store"
    assert (await viewer.get("/api/events")).headers["cache-control"] == "no-store"
    assert (await viewer.get("/")).headers["cache-control"] == "no-store"
    assert (await viewer.get("/api/session")).headers["cache-control"] == "no-store"
    assert (await viewer.get("/static/console.css")).headers["cache-control"] == "no-cache"


def _read_only_paths(app: FastAPI) -> list[str]:
    # FastAPI 0.16x keeps included routers as wrappers; this walks the routes inside them.
    methods: dict[str, set[str]] = {}
    for route in iter_route_contexts(app.routes):
        if isinstance(route.original_route, APIRoute) and route.path_format:
            methods.setdefault(route.path_format, set()).update(route.methods or ())
    paths = [path for path, allowed in methods.items() if allowed <= {"GET", "HEAD"}]
    return [path.replace("{job_id}", "J1").replace("{approval_id}", "A1") for path in paths]


@pytest.mark.parametrize("method", ["POST", "PUT", "PATCH", "DELETE"])
async def test_read_only_routes_refuse_writes(
    app: FastAPI, operator: LoggedIn, method: str
) -> None:
    paths = [*_read_only_paths(app), "/static/status.js"]
    assert {"/", "/api/status", "/api/events", "/api/jobs/J1", "/login"} <= set(paths)
    for path in paths:
        response = await operator.client.request(
            method, path, headers={"X-CSRF-Token": operator.csrf}
        )
        assert response.status_code == 405, (method, path)


async def test_event_stream_refuses_when_the_lifespan_is_not_running(viewer: LoggedIn) -> None:
    # ASGITransport runs no lifespan: a stream would never see a change, so it is refused.
    response = await viewer.get("/api/events")

    assert response.status_code == 503
    assert response.json() == {"error": "event stream not available"}


async def test_page_renders_the_notice_and_state_without_script(
    viewer: LoggedIn, feeds: Feeds
) -> None:
    await feeds.safety.publish(estop_snapshot())

    response = await viewer.get("/")
    html = response.text

    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    assert NOT_SAFETY_NOTICE in " ".join(html.split())
    assert re.search(r'id="safety-state">NOT SAFE<', html)
    assert 'data-reason="estop">Emergency stop pressed<' in html
    assert 'id="sim-badge"' in html
    assert 'id="program">7<' in html
    assert 'id="user">viewer<' in html


@pytest.mark.parametrize("path", ["/", "/login"])
async def test_pages_have_no_inline_script_or_style(viewer: LoggedIn, path: str) -> None:
    html = (await viewer.get(path)).text

    assert "<form" in html or 'id="safety"' in html
    for tag in re.findall(r"<script\b[^>]*>", html):
        # Only external scripts, and the one JSON data block the browser never executes.
        assert 'src="' in tag or 'type="application/json"' in tag, tag
    assert not re.search(r"\sstyle=", html)
    assert not re.search(r"\son[a-z]+=", html)
    assert "http://" not in html.replace("http://console/static/", "")
    assert "https://" not in html


def _create_app(feeds: Feeds, services: Services, **overrides: object) -> FastAPI:
    arguments: dict[str, object] = {
        "safety": feeds.safety,
        "cell": feeds.cell,
        "sim": False,
        "identity": services.identity,
        "approvals": services.desk,
        "jobs": services.jobs,
        "secret": secrets.token_bytes(32),
        **overrides,
    }
    return create_app(**arguments)  # type: ignore[arg-type]


def test_heartbeat_must_be_positive(feeds: Feeds, services: Services) -> None:
    with pytest.raises(ValueError, match="heartbeat_s"):
        _create_app(feeds, services, heartbeat_s=0)


def test_a_short_secret_is_refused(feeds: Feeds, services: Services) -> None:
    with pytest.raises(ValueError, match="secret"):
        _create_app(feeds, services, secret=b"0123456789")
