"""The console says how the services are confined, and warns when the kernel could not do all."""

from __future__ import annotations

from fastapi import FastAPI

from tests.web.web_support import LoggedIn
from web._confinement import give_confinement

PARTLY = {
    "state": "partly confined",
    "landlock_abi": 0,
    "enforced": ["no_new_privs", "seccomp"],
    "not_enforced": ["Landlock file rules (reading other services' files)"],
    "uid": 1000,
}


async def test_a_console_without_a_report_says_nothing_of_confinement(viewer: LoggedIn) -> None:
    body = (await viewer.get("/api/status")).json()
    assert body["confinement"] is None
    assert 'id="confinement"' not in (await viewer.get("/")).text


async def test_an_unconfined_cell_is_shown_as_such_on_the_overview(
    app: FastAPI, viewer: LoggedIn
) -> None:
    give_confinement(app, PARTLY, own_user=False)
    body = (await viewer.get("/api/status")).json()
    assert body["confinement"]["state"] == "partly confined"
    assert body["confinement"]["own_user"] is False
    assert body["confinement"]["not_enforced"] == PARTLY["not_enforced"]
    page = (await viewer.get("/")).text
    assert "Partly confined" in page
    assert "Landlock file rules (reading other services&#39; files)" in page
    assert "One shared uid" in page
