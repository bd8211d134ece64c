"""`GET /api/status`, the page's first render, the security headers and the read-only surface."""

from __future__ import annotations

import dataclasses
import re

import httpx
import pytest
from fastapi import FastAPI
from fastapi.routing import RouteContext, iter_route_contexts
from starlette.routing import Mount
from starlette.staticfiles import StaticFiles

from cell._types import CellMode, CellStatus, RobotMode, SafetyReason, SafetySnapshot, StopCause
from tests.web.web_support import (
    LINK_SINCE_ISO,
    Feeds,
    estop_snapshot,
    running_cell_status,
    safe_snapshot,
)
from web import create_app

NOT_SAFETY_NOTICE = (
    "This console is not a safety function. The safety PLC, the robot's safety controller and "
    "the hard-wired e-stop are the safety layer."
)


async def test_status_of_a_safe_running_cell(client: httpx.AsyncClient, feeds: Feeds) -> None:
    await feeds.safety.publish(safe_snapshot(revision=7))
    await feeds.cell.publish(running_cell_status(cycle_count=41))

    response = await client.get("/api/status")

    assert response.status_code == 200
    assert response.headers["content-type"] == "application/json"
    assert response.json() == {
        "safety": {
            "ok": True,
            "reasons": [],
            "reason_texts": [],
            "revision": 7,
            "stop_cause": "none",
            "mode": "auto",
            "age_ms": 12,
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
    }


async def test_status_of_an_estop_names_every_reason(
    client: httpx.AsyncClient, feeds: Feeds
) -> None:
    await feeds.safety.publish(dataclasses.replace(estop_snapshot(revision=8), mode=CellMode.T1))
    await feeds.cell.publish(
        dataclasses.replace(
            running_cell_status(), robot_mode=RobotMode.SAFETY_STOP, active_program=0
        )
    )

    body = (await client.get("/api/status")).json()

    assert body["safety"] == {
        "ok": False,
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
    }
    assert body["cell"]["robot_mode"] == "safety_stop"
    assert body["cell"]["program"] == 0


async def test_link_down_shows_down_when_either_feed_says_so(
    client: httpx.AsyncClient, feeds: Feeds
) -> None:
    lost = SafetySnapshot.unknown("modbus://127.0.0.1:5020")
    await feeds.safety.publish(lost)

    body = (await client.get("/api/status")).json()

    # The cell feed still says up (it lags), but the safety feed knows the link is gone.
    assert body["link"] == {"up": False, "since": LINK_SINCE_ISO}
    assert body["safety"]["ok"] is False
    assert body["safety"]["reasons"] == ["link_down"]
    assert body["safety"]["stop_cause"] == "unknown"
    assert body["safety"]["mode"] == "unknown"


async def test_nothing_read_yet_gives_no_link_time(client: httpx.AsyncClient, feeds: Feeds) -> None:
    await feeds.safety.publish(SafetySnapshot.unknown("modbus://127.0.0.1:5020"))
    await feeds.cell.publish(CellStatus.unknown())

    body = (await client.get("/api/status")).json()

    assert body["link"] == {"up": False, "since": None}
    assert body["cell"]["robot_mode"] == "disconnected"


async def test_every_enum_value_has_a_name_the_api_can_return(
    client: httpx.AsyncClient, feeds: Feeds
) -> None:
    for reason, cause in zip(list(SafetyReason), [*StopCause] * 3, strict=False):
        snapshot = dataclasses.replace(estop_snapshot(), reasons=(reason,), stop_cause=cause)
        await feeds.safety.publish(snapshot)
        body = (await client.get("/api/status")).json()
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
        "link",
        "job",
    }
    assert "/api/events" in schema["paths"]
    # Swagger UI and ReDoc load scripts from a CDN, which the CSP would block anyway.
    assert (await client.get("/docs")).status_code == 404
    assert (await client.get("/redoc")).status_code == 404


@pytest.mark.parametrize("path", ["/", "/api/status", "/static/status.js", "/no-such-page"])
async def test_security_headers_on_every_response(client: httpx.AsyncClient, path: str) -> None:
    response = await client.get(path)

    assert response.headers["content-security-policy"] == (
        "default-src 'self'; script-src 'self'; style-src 'self'; object-src 'none'; "
        "base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
    )
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["referrer-policy"] == "no-referrer"
    assert response.headers["x-frame-options"] == "DENY"


async def test_live_state_is_never_cached(client: httpx.AsyncClient) -> None:
    assert (await client.get("/api/status")).headers["cache-control"] == "no-store"
    assert (await client.get("/api/events")).headers["cache-control"] == "no-store"
    assert (await client.get("/")).headers["cache-control"] == "no-store"
    assert (await client.get("/static/console.css")).headers["cache-control"] == "no-cache"


def _routes(app: FastAPI) -> list[RouteContext]:
    # FastAPI 0.16x keeps included routers as wrappers; this walks the routes inside them.
    return list(iter_route_contexts(app.routes))


def test_no_route_accepts_a_write(app: FastAPI) -> None:
    routes = _routes(app)

    assert {route.path for route in routes} >= {"/", "/api/status", "/api/events", "/static"}
    for route in routes:
        if isinstance(route.original_route, Mount):
            assert isinstance(route.original_route.app, StaticFiles), route.path
            continue
        assert route.methods is not None, route.path
        assert route.methods <= {"GET", "HEAD"}, (route.path, route.methods)


@pytest.mark.parametrize("method", ["POST", "PUT", "PATCH", "DELETE"])
async def test_writes_are_refused_everywhere(
    app: FastAPI, client: httpx.AsyncClient, method: str
) -> None:
    paths = [route.path for route in _routes(app) if route.methods and route.path]
    paths.append("/static/status.js")
    assert len(paths) >= 4
    for path in paths:
        response = await client.request(method, path)
        assert response.status_code == 405, (method, path)


async def test_event_stream_refuses_when_the_lifespan_is_not_running(
    client: httpx.AsyncClient,
) -> None:
    # ASGITransport runs no lifespan: a stream would never see a change, so it is refused.
    response = await client.get("/api/events")

    assert response.status_code == 503


async def test_page_renders_the_notice_and_state_without_script(
    client: httpx.AsyncClient, feeds: Feeds
) -> None:
    await feeds.safety.publish(estop_snapshot())

    response = await client.get("/")
    html = response.text

    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    assert NOT_SAFETY_NOTICE in " ".join(html.split())
    assert re.search(r'id="safety-state">NOT SAFE<', html)
    assert 'data-reason="estop">Emergency stop pressed<' in html
    assert 'id="sim-badge"' in html
    assert 'id="program">7<' in html


async def test_page_has_no_inline_script_or_style(client: httpx.AsyncClient) -> None:
    html = (await client.get("/")).text

    for tag in re.findall(r"<script\b[^>]*>", html):
        # Only external scripts, and the one JSON data block the browser never executes.
        assert 'src="' in tag or 'type="application/json"' in tag, tag
    assert not re.search(r"\sstyle=", html)
    assert not re.search(r"\son[a-z]+=", html)
    assert "http://" not in html.replace("http://console/static/", "")
    assert "https://" not in html


def test_heartbeat_must_be_positive(feeds: Feeds) -> None:
    with pytest.raises(ValueError, match="heartbeat_s"):
        create_app(safety=feeds.safety, cell=feeds.cell, sim=False, heartbeat_s=0)
