"""`/api/session`: logging in relays to the identity service, the cookie, CSRF, logout, limits."""

from __future__ import annotations

import hashlib
import hmac

import httpx
from fastapi import FastAPI

from tests.web.web_support import GENERIC_REFUSAL, LoggedIn, Services, log_in
from web._console import console_of


async def test_login_sets_an_http_only_strict_cookie_and_returns_a_csrf_token(
    client: httpx.AsyncClient, services: Services
) -> None:
    response = await client.post("/api/session", json={"username": "op1", "password": "op1-sim"})

    assert response.status_code == 200
    body = response.json()
    assert body["user"] == "op1"
    assert body["roles"] == ["operator"]
    assert body["expires_at"].endswith("Z")
    cookie = response.headers["set-cookie"]
    token = next(iter(services.identity.sessions))
    attributes = [part.strip().lower() for part in cookie.split(";")]
    assert attributes[0] == f"cell_session={token}".lower()
    assert "httponly" in attributes
    assert "samesite=strict" in attributes
    assert "path=/" in attributes
    # Plain HTTP in sim: a Secure cookie would never come back.
    assert "secure" not in attributes
    # The token is the identity service's; the CSRF token is derived from it, and differs.
    assert len(body["csrf_token"]) == 64
    assert body["csrf_token"] != token
    login = services.identity.called("login")[0]
    assert login.args == ("op1", "op1-sim", "127.0.0.1")


async def test_the_csrf_token_is_an_hmac_of_the_session_token(
    app: FastAPI, client: httpx.AsyncClient, services: Services
) -> None:
    operator = await log_in(client, "op1")
    token = next(iter(services.identity.sessions))
    secret = console_of(app).secret

    assert operator.csrf == hmac.new(secret, token.encode(), hashlib.sha256).hexdigest()


async def test_the_session_says_who_is_logged_in(operator: LoggedIn) -> None:
    response = await operator.get("/api/session")

    assert response.status_code == 200
    assert response.json()["user"] == "op1"
    assert response.json()["csrf_token"] == operator.csrf


async def test_without_a_session_the_api_answers_401(client: httpx.AsyncClient) -> None:
    response = await client.get("/api/session")

    assert response.status_code == 401
    assert response.json() == {"error": "log in first"}


async def test_a_wrong_password_gets_the_identity_services_generic_reason(
    client: httpx.AsyncClient,
) -> None:
    for username in ("op1", "nobody"):
        response = await client.post(
            "/api/session", json={"username": username, "password": "guess"}
        )
        assert response.status_code == 401
        assert response.json() == {"error": GENERIC_REFUSAL}
        assert "set-cookie" not in response.headers


async def test_the_mes_account_may_not_log_in_to_the_console(
    client: httpx.AsyncClient, services: Services
) -> None:
    response = await client.post("/api/session", json={"username": "mes", "password": "mes-sim"})

    assert response.status_code == 403
    assert "MES" in response.json()["error"]
    assert "set-cookie" not in response.headers
    # The identity service opened a session for the right password; the console ended it.
    assert services.identity.sessions == {}
    assert len(services.identity.called("logout")) == 1


async def test_failed_logins_are_limited_per_address(
    client: httpx.AsyncClient, services: Services
) -> None:
    for _ in range(10):
        response = await client.post("/api/session", json={"username": "op1", "password": "x"})
        assert response.status_code == 401

    # The eleventh try is refused before the identity service hears of it, right password or not.
    response = await client.post("/api/session", json={"username": "op1", "password": "op1-sim"})
    assert response.status_code == 429
    assert response.headers["retry-after"] == "60"
    assert "too many failed logins" in response.json()["error"]
    assert len(services.identity.called("login")) == 10

    await services.clock.advance(61)
    response = await client.post("/api/session", json={"username": "op1", "password": "op1-sim"})
    assert response.status_code == 200


async def test_successful_logins_do_not_count_against_the_limit(client: httpx.AsyncClient) -> None:
    for _ in range(15):
        await log_in(client, "viewer")


async def test_a_second_login_ends_the_first_session(
    client: httpx.AsyncClient, services: Services
) -> None:
    await log_in(client, "viewer")
    first = set(services.identity.sessions)

    await log_in(client, "op1")

    assert not first & set(services.identity.sessions)
    assert [s.username for s in services.identity.sessions.values()] == ["op1"]


async def test_logout_ends_the_session_and_clears_the_cookie(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.delete("/api/session")

    assert response.status_code == 204
    assert services.identity.sessions == {}
    assert 'cell_session=""' in response.headers["set-cookie"]
    assert "max-age=0" in response.headers["set-cookie"].lower()
    assert (await operator.get("/api/status")).status_code == 401


async def test_logout_needs_the_csrf_header(operator: LoggedIn, services: Services) -> None:
    response = await operator.client.delete("/api/session")

    assert response.status_code == 403
    assert "X-CSRF-Token" in response.json()["error"]
    assert len(services.identity.sessions) == 1


async def test_an_ended_session_gets_401_and_the_stale_cookie_is_cleared(
    operator: LoggedIn, services: Services
) -> None:
    services.identity.expire_all()

    response = await operator.get("/api/jobs")

    assert response.status_code == 401
    assert response.json() == {"error": "your session has ended; log in again"}
    assert 'cell_session=""' in response.headers["set-cookie"]
    assert services.jobs.calls == []


async def test_login_body_is_validated(client: httpx.AsyncClient, services: Services) -> None:
    cases = [
        ({"username": "op1"}, "password"),
        ({"username": "", "password": "x"}, "username"),
        ({"username": "op1", "password": 7}, "password"),
        ({"username": "op1", "password": "x", "role": "admin"}, "role"),
    ]
    for body, field in cases:
        response = await client.post("/api/session", json=body)
        assert response.status_code == 422, body
        assert response.json()["field"] == field
    assert services.identity.calls == []


async def test_identity_down_at_login_is_a_503(
    client: httpx.AsyncClient, services: Services
) -> None:
    services.identity.down = True

    response = await client.post("/api/session", json={"username": "op1", "password": "op1-sim"})

    assert response.status_code == 503
    assert response.json() == {"error": "the identity service is unavailable, try again"}
