"""The HTTP API as integrators script against it: a snapshot of every route with its methods
and roles, and an OpenAPI schema that documents each request and answer."""

from __future__ import annotations

import json
import os
from pathlib import Path

import httpx
from fastapi import FastAPI
from fastapi.routing import APIRoute, iter_route_contexts

from web._roles import rule_for

SNAPSHOT = Path(__file__).with_name("routes.json")
# `CELL_UPDATE_SNAPSHOTS=1 pytest tests/web/test_openapi.py` rewrites it after a deliberate change.
UPDATE = os.environ.get("CELL_UPDATE_SNAPSHOTS") == "1"


def _route_table(app: FastAPI) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = []
    for context in iter_route_contexts(app.routes):
        route = context.original_route
        if not isinstance(route, APIRoute):
            continue
        for method in sorted(route.methods or ()):
            rule = rule_for(method, route.path_format)
            assert rule is not None, (method, route.path_format)
            rows.append(
                {
                    "method": method,
                    "path": route.path_format,
                    "roles": "public" if rule.public else sorted(r.value for r in rule.roles),
                    "in_openapi": route.include_in_schema,
                }
            )
    return sorted(rows, key=lambda row: (str(row["path"]), str(row["method"])))


def test_the_routes_match_the_snapshot(app: FastAPI) -> None:
    table = _route_table(app)
    if UPDATE:
        # One route a line, so a change reads as a one-line diff.
        lines = ",\n".join(f"  {json.dumps(row)}" for row in table)
        SNAPSHOT.write_text(f"[\n{lines}\n]\n")
    snapshot = json.loads(SNAPSHOT.read_text())

    assert table == snapshot, (
        "the routes changed: integrators script against them (DESIGN §10.1). If the change is "
        "meant, rerun with CELL_UPDATE_SNAPSHOTS=1 and commit tests/web/routes.json"
    )


async def test_openapi_lists_every_api_route(app: FastAPI, client: httpx.AsyncClient) -> None:
    schema = (await client.get("/openapi.json")).json()

    documented = {
        (method.upper(), path)
        for path, operations in schema["paths"].items()
        for method in operations
    }
    expected = {(row["method"], row["path"]) for row in _route_table(app) if row["in_openapi"]}
    assert documented == expected


async def test_every_operation_documents_its_answers(client: httpx.AsyncClient) -> None:
    schema = (await client.get("/openapi.json")).json()

    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            where = f"{method.upper()} {path}"
            assert operation.get("summary"), where
            responses = operation["responses"]
            success = next(code for code in responses if code.startswith("2"))
            if success != "204":
                content = responses[success]["content"]
                assert content, where
                if "application/json" in content:
                    assert content["application/json"]["schema"], where
            if path != "/api/session" or method != "post":
                assert {"401", "403", "503"} <= set(responses), where
            if "422" in responses:
                assert responses["422"]["content"]["application/json"]["schema"] == {
                    "$ref": "#/components/schemas/FieldErrorOut"
                }, where
            if method == "post" and "requestBody" in operation:
                body = operation["requestBody"]["content"]["application/json"]["schema"]
                assert "$ref" in body or "anyOf" in body, where
    # FastAPI's own validation error shape is replaced everywhere by ours.
    assert "HTTPValidationError" not in schema["components"]["schemas"]


async def test_openapi_documents_the_session_cookie_and_the_csrf_header(
    client: httpx.AsyncClient,
) -> None:
    schema = (await client.get("/openapi.json")).json()
    schemes = schema["components"]["securitySchemes"]
    paths = schema["paths"]

    # Both together on a change, the cookie alone on a read, nothing to log in.
    assert paths["/api/jobs"]["post"]["security"] == [{"session": [], "csrf": []}]
    assert paths["/api/jobs"]["get"]["security"] == [{"session": []}]
    assert paths["/api/session"]["post"]["security"] == []
    assert paths["/api/leases/{lease_id}/revoke"]["post"]["x-roles"] == ["admin", "supervisor"]

    assert schemes["session"] == {
        "type": "apiKey",
        "in": "cookie",
        "name": "cell_session",
        "description": "Set by `POST /api/session`; HttpOnly, SameSite=Strict.",
    }
    assert schemes["csrf"]["in"] == "header"
    assert schemes["csrf"]["name"] == "X-CSRF-Token"


async def test_the_documented_shapes_keep_the_design_field_names(
    client: httpx.AsyncClient,
) -> None:
    schemas = (await client.get("/openapi.json")).json()["components"]["schemas"]

    assert {"user", "roles", "csrf_token"} <= set(schemas["SessionOut"]["properties"])
    assert set(schemas["JobIn"]["properties"]) >= {
        "id",
        "program",
        "runs_planned",
        "priority",
        "name",
        "parameters",
    }
    assert set(schemas["JobIn"]["required"]) == {"id", "program", "runs_planned"}
    assert {
        "id",
        "program",
        "runs_planned",
        "state",
        "substate",
        "runs_completed",
        "parts_good",
        "parts_bad",
        "result",
        "history",
    } <= set(schemas["JobOut"]["properties"])
    assert schemas["JobState"]["enum"] == [
        "NotAllowedToStart",
        "AllowedToStart",
        "Running",
        "Interrupted",
        "Ended",
        "Aborted",
    ]
    assert {
        "id",
        "action",
        "job_id",
        "program",
        "requested_by",
        "requested_via",
        "requested_at",
        "expires_at",
        "safety_then",
        "safety_now",
    } <= set(schemas["ApprovalOut"]["properties"])
    assert set(schemas["RejectIn"]["required"]) == {"password", "comment"}
    assert set(schemas["ApproveIn"]["required"]) == {"password"}
