"""Deny by default: every route checks the session, the role table and the CSRF token on the
server, and a refused call changes nothing in the services behind the console."""

from __future__ import annotations

import httpx
import pytest
from fastapi import FastAPI
from fastapi.routing import APIRoute, iter_route_contexts

from cell._approvaltypes import Role
from cell._jobtypes import JobState
from tests.web.web_support import (
    SIM_USERS,
    LoggedIn,
    Services,
    approval_record,
    job_status,
    lease_info,
    log_in,
)
from web._app import _check_every_route_has_a_rule
from web._roles import ROUTE_RULES, RouteRule

USER_OF_ROLE = {
    Role.VIEWER: "viewer",
    Role.OPERATOR: "op1",
    Role.SUPERVISOR: "sup1",
    Role.ADMIN: "admin",
}

GUARDED = [rule for rule in ROUTE_RULES if not rule.public]
MUTATING = [rule for rule in GUARDED if rule.mutating]
READS = [rule for rule in GUARDED if not rule.mutating]


def _url(rule: RouteRule) -> str:
    return (
        rule.path.replace("{job_id}", "J1")
        .replace("{approval_id}", "A1")
        .replace("{lease_id}", "L1")
    )


def _body(rule: RouteRule, user: str) -> object:
    """A body the route would accept, so only the check under test can refuse it."""
    password = SIM_USERS[user][0]
    if rule.path == "/api/jobs":
        return {"id": "J2", "program": 3, "runs_planned": 5}
    if rule.path.endswith(("/reject", "/revoke")):
        return {"password": password, "comment": "not today"}
    if rule.path.endswith("/approve"):
        return {"password": password}
    return None


def _rule_id(rule: RouteRule) -> str:
    return f"{rule.method} {rule.path}"


@pytest.fixture(autouse=True)
def _something_to_act_on(services: Services) -> None:
    services.jobs.put(job_status("J1", JobState.NOT_ALLOWED_TO_START))
    # Requested by someone none of the test users is, so four-eyes never refuses them.
    services.desk.records["A1"] = approval_record("A1", requester="op9")
    services.desk.lease_list["L1"] = lease_info("L1")


def _nothing_changed(services: Services) -> None:
    assert services.jobs.changes == []
    assert services.stop.calls == []
    assert services.desk.called("sign", "revoke_lease") == []
    assert services.jobs.jobs["J1"].state is JobState.NOT_ALLOWED_TO_START
    assert "J2" not in services.jobs.jobs
    assert "L1" in services.desk.lease_list


async def _call(
    client: httpx.AsyncClient, rule: RouteRule, user: str, csrf: str | None
) -> httpx.Response:
    headers = {} if csrf is None else {"X-CSRF-Token": csrf}
    body = _body(rule, user)
    return await client.request(
        rule.method, _url(rule), headers=headers, json=body if body is not None else None
    )


async def test_every_route_without_a_session_is_refused(
    client: httpx.AsyncClient, services: Services
) -> None:
    for rule in GUARDED:
        response = await _call(client, rule, "admin", csrf=None)
        if rule.page:
            assert response.status_code == 303, _rule_id(rule)
            assert response.headers["location"] == "/login"
        else:
            assert response.status_code == 401, _rule_id(rule)
            assert response.json() == {"error": "log in first"}
    _nothing_changed(services)
    # Nobody was even asked: without a cookie there is nothing to check.
    assert services.identity.calls == []


async def test_the_login_page_and_the_login_are_public(client: httpx.AsyncClient) -> None:
    assert [rule.path for rule in ROUTE_RULES if rule.public] == ["/login", "/api/session"]
    assert (await client.get("/login")).status_code == 200


async def test_a_viewer_may_read_everything(viewer: LoggedIn) -> None:
    # Everything but the user list and its page: who may log in is for admins to see.
    admin_reads = {_rule_id(rule) for rule in READS if Role.VIEWER not in rule.roles}
    assert admin_reads == {"GET /api/users", "GET /users"}
    for rule in READS:
        if Role.VIEWER not in rule.roles:
            assert (await viewer.get(_url(rule))).status_code == 403, _rule_id(rule)
            continue
        response = await viewer.get(_url(rule))
        # The event stream needs the lifespan, which ASGITransport does not run.
        expected = 503 if rule.path == "/api/events" else 200
        assert response.status_code == expected, (_rule_id(rule), response.text)


async def test_a_page_not_for_the_role_is_a_page_that_says_why(viewer: LoggedIn) -> None:
    # A person who follows a link to a page they may not see gets a page, not the API's JSON.
    response = await viewer.get("/users")
    assert response.status_code == 403
    assert response.headers["content-type"].startswith("text/html")
    assert "This page is not for your role" in response.text
    assert "your roles (viewer) may not do this; it needs admin" in response.text
    assert 'href="/"' in response.text
    assert "not a safety function" in response.text
    # The API behind it still answers in its one error shape.
    api = await viewer.get("/api/users")
    assert api.status_code == 403 and "needs admin" in api.json()["error"]


async def test_a_viewer_may_change_nothing(viewer: LoggedIn, services: Services) -> None:
    forbidden = [rule for rule in MUTATING if Role.VIEWER not in rule.roles]
    # All but logging out, and verifying the ledger (a POST only because it is slow).
    assert len(forbidden) == len(MUTATING) - 2

    for rule in forbidden:
        response = await _call(viewer.client, rule, "viewer", viewer.csrf)
        assert response.status_code == 403, _rule_id(rule)
        assert response.json()["error"].startswith("your roles (viewer) may not do this")
    _nothing_changed(services)


@pytest.mark.parametrize("role", list(USER_OF_ROLE), ids=lambda role: role.value)
async def test_each_role_may_do_exactly_what_the_table_says(
    client: httpx.AsyncClient, role: Role
) -> None:
    user = await log_in(client, USER_OF_ROLE[role])
    for rule in MUTATING:
        if rule.path == "/api/session":
            continue  # logging out would end the test's session
        response = await _call(client, rule, user.user, user.csrf)
        if role in rule.roles:
            # Allowed: the service may still refuse (a state, a conflict), but not the console.
            assert response.status_code not in (401, 403), (role, _rule_id(rule), response.text)
        else:
            assert response.status_code == 403, (role, _rule_id(rule))
            assert "may not do this" in response.json()["error"]


def test_supervisors_may_revoke_leases_and_operators_may_not() -> None:
    revoke = next(rule for rule in ROUTE_RULES if rule.path.endswith("/revoke"))
    assert revoke.roles == {Role.SUPERVISOR, Role.ADMIN}
    assert all(Role.MES not in rule.roles for rule in ROUTE_RULES)


async def test_a_mutating_call_without_the_csrf_header_changes_nothing(
    client: httpx.AsyncClient, services: Services
) -> None:
    other = await log_in(client, "op2")
    admin = await log_in(client, "admin")
    sessions = dict(services.identity.sessions)
    checks = len(services.identity.called("check"))

    almost = admin.csrf[:-1] + ("1" if admin.csrf.endswith("0") else "0")
    for rule in MUTATING:
        for csrf in (None, "", other.csrf, almost, "x" * 64):
            response = await _call(client, rule, "admin", csrf)
            assert response.status_code == 403, (_rule_id(rule), csrf, response.text)
            assert "X-CSRF-Token" in response.json()["error"]

    _nothing_changed(services)
    assert services.identity.sessions == sessions
    # A forged call is refused before the identity service is asked (or its timer refreshed).
    assert len(services.identity.called("check")) == checks


async def test_an_ended_session_changes_nothing(
    client: httpx.AsyncClient, services: Services
) -> None:
    admin = await log_in(client, "admin")
    token = client.cookies["cell_session"]
    services.identity.expire_all()

    for rule in MUTATING:
        # Each 401 clears the cookie; put the ended session's token back for the next route.
        client.cookies.set("cell_session", token)
        response = await _call(client, rule, "admin", admin.csrf)
        assert response.status_code == 401, _rule_id(rule)
        assert response.json() == {"error": "your session has ended; log in again"}
    _nothing_changed(services)


def test_every_route_has_exactly_one_rule(app: FastAPI) -> None:
    routes = {
        (method, context.path_format)
        for context in iter_route_contexts(app.routes)
        if isinstance(context.original_route, APIRoute)
        for method in context.methods or ()
    }

    assert routes == {(rule.method, rule.path) for rule in ROUTE_RULES}


async def test_a_route_without_a_rule_is_refused_and_fails_the_build(
    app: FastAPI, operator: LoggedIn
) -> None:
    async def extra() -> dict[str, str]:
        return {"reached": "yes"}

    app.add_api_route("/api/forgotten", extra, methods=["GET"])

    with pytest.raises(RuntimeError, match="GET /api/forgotten"):
        _check_every_route_has_a_rule(app)
    response = await operator.get("/api/forgotten")
    assert response.status_code == 403
    assert response.json() == {"error": "denied: this route has no authorisation rule"}
