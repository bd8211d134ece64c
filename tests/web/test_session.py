"""`/api/session`: logging in relays to the identity service, the cookie, CSRF, logout, limits."""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI

from cell._types import AuditEntryDraft
from cell.approval import IdentityService, IdentityStore, LoginLimits
from tests.cell.approval.conftest import cheap_hasher
from tests.web.web_support import GENERIC_REFUSAL, Feeds, LoggedIn, Services, log_in
from web import create_app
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
    assert login.args == ("op1", "op1-sim", "127.0.0.1", "http:127.0.0.1")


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


async def test_the_login_names_its_source_and_a_locked_source_is_told_when_to_retry(
    client: httpx.AsyncClient, services: Services
) -> None:
    response = await client.post("/api/session", json={"username": "op1", "password": "x"})
    assert response.status_code == 401
    # The identity service counts failed logins per source: the console says which address.
    assert services.identity.called("login")[-1].args[-1] == "http:127.0.0.1"

    services.identity.locked_sources["http:127.0.0.1"] = 30
    response = await client.post("/api/session", json={"username": "op1", "password": "op1-sim"})
    assert response.status_code == 429
    assert response.headers["retry-after"] == "30"
    assert response.json()["error"] == (
        "too many failed logins from this client; try again in 30 s"
    )
    assert "set-cookie" not in response.headers

    del services.identity.locked_sources["http:127.0.0.1"]
    response = await client.post("/api/session", json={"username": "op1", "password": "op1-sim"})
    assert response.status_code == 200


@pytest.fixture
def identity_app(feeds: Feeds, services: Services, tmp_path: Path) -> Iterator[FastAPI]:
    """The console in front of the real identity service (in-process, on the fake clock)."""
    store = IdentityStore(
        tmp_path / "identity.sqlite3", cheap_hasher(), services.clock.wall_ns, "test"
    )
    # Without the short delay for each failure (tests/cell/approval covers it).
    limits = LoginLimits(first_delay_s=0.0)
    identity = IdentityService(store, services.clock, _no_ledger, limits=limits)
    identity.prepare_users(sim=True)
    try:
        yield create_app(
            safety=feeds.safety,
            cell=feeds.cell,
            sim=True,
            identity=identity,
            approvals=services.desk,
            jobs=services.jobs,
            secret=secrets.token_bytes(32),
            clock=services.clock,
        )
    finally:
        store.close()


async def _no_ledger(draft: AuditEntryDraft) -> int:
    return 0


async def test_failed_logins_lock_the_address_not_the_account(
    identity_app: FastAPI, services: Services
) -> None:
    clock = services.clock
    stranger = httpx.ASGITransport(app=identity_app, client=("10.0.0.66", 40000))
    panel = httpx.ASGITransport(app=identity_app, client=("10.0.0.7", 40001))
    async with (
        httpx.AsyncClient(transport=stranger, base_url="http://console") as guesser,
        httpx.AsyncClient(transport=panel, base_url="http://console") as operator,
    ):
        answers = []
        for n in range(5):
            response = await guesser.post(
                "/api/session", json={"username": "op1", "password": f"guess-{n}"}
            )
            answers.append(response.status_code)
        assert answers == [401] * 5
        refused = await guesser.post(
            "/api/session", json={"username": "op1", "password": "op1-sim"}
        )
        assert refused.status_code == 429, "the guessing address is locked, right password or not"
        assert refused.headers["retry-after"] == "30"
        # The same account from another address logs in at once.
        response = await operator.post(
            "/api/session", json={"username": "op1", "password": "op1-sim"}
        )
        assert response.status_code == 200, response.text
        await clock.advance(30)
        response = await guesser.post(
            "/api/session", json={"username": "op1", "password": "op1-sim"}
        )
        assert response.status_code == 200, "the lock ends after its 30 s"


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
