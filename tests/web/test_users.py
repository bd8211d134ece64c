"""`/api/users` on a real `cell run --sim`: an admin adds, disables, re-enables, resets and
re-roles users and the people concerned notice at once; everyone else is refused on every route."""

from __future__ import annotations

import httpx
import pytest

from tests.conftest import RunningCell

pytestmark = pytest.mark.timeout(120)

USER_ROUTES = (
    ("GET", "/api/users", None),
    ("POST", "/api/users", {"username": "x1", "roles": ["viewer"], "password": "x1-password"}),
    ("POST", "/api/users/op2/password", {"password": "op2-password"}),
    ("POST", "/api/users/op2/disable", None),
    ("POST", "/api/users/op2/enable", None),
    ("PUT", "/api/users/op2/roles", {"roles": ["viewer"]}),
)


def _log_in(cell: RunningCell, username: str, password: str) -> httpx.Response:
    with httpx.Client(base_url=cell.base_url, timeout=5.0) as client:
        return client.post("/api/session", json={"username": username, "password": password})


def test_an_admin_manages_users_and_the_people_concerned_notice(running_cell: RunningCell) -> None:
    admin = running_cell.client("admin", "admin-sim")

    added = admin.post(
        "/api/users", json={"username": "dave", "roles": ["operator"], "password": "dave-pass-1"}
    )
    assert added.status_code == 201, added.text
    assert added.json()["user"]["roles"] == ["operator"]
    assert added.json()["user"]["disabled"] is False
    dave = running_cell.client("dave", "dave-pass-1")
    assert dave.get("/api/session").json()["roles"] == ["operator"]
    listed = {user["username"]: user for user in admin.get("/api/users").json()}
    assert listed["dave"]["roles"] == ["operator"] and "password" not in listed["dave"]

    # Disabled: the open session ends at once, and the password no longer opens one.
    disabled = admin.post("/api/users/dave/disable")
    assert disabled.status_code == 200, disabled.text
    assert disabled.json()["sessions_ended"] == 1
    assert dave.get("/api/status").status_code == 401
    assert _log_in(running_cell, "dave", "dave-pass-1").status_code == 401

    assert admin.post("/api/users/dave/enable").status_code == 200
    dave = running_cell.client("dave", "dave-pass-1")

    # A new password: the old one and the session made with it are gone.
    reset = admin.post("/api/users/dave/password", json={"password": "dave-pass-2"})
    assert reset.status_code == 200, reset.text
    assert dave.get("/api/status").status_code == 401
    assert _log_in(running_cell, "dave", "dave-pass-1").status_code == 401
    dave = running_cell.client("dave", "dave-pass-2")

    # New roles apply to the open session at once.
    roles = admin.put("/api/users/dave/roles", json={"roles": ["viewer"]})
    assert roles.status_code == 200, roles.text
    assert dave.get("/api/session").json()["roles"] == ["viewer"]
    assert (
        dave.post("/api/jobs", json={"id": "J1", "program": 1, "runs_planned": 1}).status_code
        == 403
    )

    # Refusals name what is wrong, in the console's error shape.
    short = admin.post(
        "/api/users", json={"username": "erin", "roles": ["viewer"], "password": "x"}
    )
    assert short.status_code == 422 and short.json()["field"] == "password"
    assert "at least 8" in short.json()["error"]
    bad_role = admin.post(
        "/api/users", json={"username": "erin", "roles": ["king"], "password": "erin-pass"}
    )
    assert bad_role.status_code == 422 and bad_role.json()["field"].startswith("roles")
    bad_name = admin.post(
        "/api/users", json={"username": "Erin Smith", "roles": ["viewer"], "password": "erin-pass"}
    )
    assert bad_name.status_code == 422 and bad_name.json()["field"] == "username"
    twice = admin.post(
        "/api/users", json={"username": "dave", "roles": ["viewer"], "password": "dave-pass-3"}
    )
    assert twice.status_code == 409 and twice.json()["refusal"] == "user_exists"
    ghost = admin.post("/api/users/ghost/disable")
    assert ghost.status_code == 404 and ghost.json()["refusal"] == "unknown_user"
    last = admin.post("/api/users/admin/disable")
    assert last.status_code == 409 and last.json()["refusal"] == "last_admin"
    demote = admin.put("/api/users/admin/roles", json={"roles": ["operator"]})
    assert demote.status_code == 409 and demote.json()["field"] == "roles"
    assert admin.get("/api/session").json()["roles"] == ["admin"]


@pytest.mark.parametrize("who", [("op1", "op1-sim"), ("viewer", "viewer-sim")])
def test_operators_and_viewers_are_refused_on_every_user_route(
    shared_cell: RunningCell, who: tuple[str, str]
) -> None:
    client = shared_cell.client(*who)
    for method, path, body in USER_ROUTES:
        response = client.request(method, path, json=body)
        assert response.status_code == 403, (method, path, response.text)
        assert "admin" in response.json()["error"]
    assert client.get("/users").status_code == 403
    # Nothing changed: op2 still logs in with the sim password and is still an operator.
    op2 = shared_cell.client("op2", "op2-sim")
    assert op2.get("/api/session").json()["roles"] == ["operator"]
