"""A viewer sees every page of a real `cell run --sim` in Debian's Chromium, with something on each
to act on, but no control that changes anything; and the server refuses every such call when the
viewer makes it by hand from the browser, with the session's own CSRF token."""

from __future__ import annotations

import pytest
from playwright.async_api import Page, expect

from cell._approvaltypes import Role
from tests.conftest import RunningCell, wait_for
from tests.web.browser_support import log_in
from web._roles import ROUTE_RULES

pytestmark = pytest.mark.timeout(120)

PAGES = ["/", "/approvals", "/jobs", "/alarms", "/audit"]

# Buttons that change nothing: moving between views, searching, the horn in this browser,
# verifying the ledger (it only reads), logging out.
HARMLESS_BUTTONS = {
    "logout",
    "horn-toggle",
    "detail-close",
    "journal-submit",
    "audit-search",
    "audit-verify",
    "audit-older",
    "audit-newest",
    "audit-clear",
}
HARMLESS_CLASSES = {"job-open"}

# Every control the console has that changes something, whatever the page.
CHANGING = [
    "#cell-stop",
    "#seat-take",
    "#seat-ask",
    "#seat-take-over",
    "#seat-release",
    "#create-form",
    "button.control",
    ".sign-open",
    ".revoke-open",
    "#alarm-rows button",
    "#nav-users",
]


def _by_hand_paths(job_id: str, approval_id: str) -> list[tuple[str, str]]:
    """Every route a viewer may not call, with real ids where it takes one."""
    paths = []
    for rule in ROUTE_RULES:
        if not rule.mutating or rule.public or Role.VIEWER in rule.roles:
            continue
        path = (
            rule.path.replace("{job_id}", job_id)
            .replace("{approval_id}", approval_id)
            .replace("{lease_id}", "L-1")
            .replace("{key}", "safety.guard_door_open")
            .replace("{username}", "op1")
        )
        paths.append((rule.method, path))
    return paths


async def _visible_buttons(page: Page) -> list[str]:
    buttons: list[str] = await page.evaluate(
        """() => [...document.querySelectorAll("button")]
            .filter((b) => b.offsetParent !== null && !b.closest("dialog:not([open])"))
            .map((b) => b.id || "." + b.className)"""
    )
    return buttons


async def test_a_viewer_sees_everything_and_can_change_nothing(
    running_cell: RunningCell, page: Page
) -> None:
    base_url = running_cell.base_url
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="a safe cell")
    op1 = running_cell.client("op1", "op1-sim")
    created = op1.post("/api/jobs", json={"id": "V-1", "program": 2, "runs_planned": 1})
    assert created.status_code == 201, created.text
    assert op1.post("/api/jobs/V-1/start").status_code == 200
    approval = wait_for(
        lambda: next((a for a in op1.get("/api/approvals").json() if a["job_id"] == "V-1"), None),
        10,
        what="a pending approval",
    )
    running_cell.mockplc("inject", "guard-open")
    wait_for(
        lambda: any(a["key"] == "safety.guard_door_open" for a in op1.get("/api/alarms").json()),
        5,
        what="the door alarm",
    )

    await log_in(page, base_url, "viewer")
    for path in PAGES:
        await page.goto(base_url + path)
        await expect(page.locator("body")).to_have_attribute("data-connection", "live")
        await expect(page.locator("#safety-banner")).to_have_attribute("data-ok", "false")
        if path == "/approvals":
            await expect(page.locator('li[data-job-id="V-1"]')).to_be_visible()
        if path == "/jobs":
            await expect(page.locator('tr[data-job-id="V-1"]')).to_be_visible()
        if path == "/alarms":
            await expect(
                page.locator('#alarm-rows tr[data-alarm-key="safety.guard_door_open"]')
            ).to_be_visible()
        for selector in CHANGING:
            await expect(page.locator(selector)).to_have_count(0)
        for button in await _visible_buttons(page):
            classes = set(button.removeprefix(".").split())
            assert button in HARMLESS_BUTTONS or classes & HARMLESS_CLASSES, (path, button)

    # By hand, from the browser's console: the viewer's own session and CSRF token.
    refused: list[list[object]] = await page.evaluate(
        """async (paths) => {
            const session = await (await fetch("/api/session")).json();
            const answers = [];
            for (const [method, path] of paths) {
                const response = await fetch(path, {
                    method,
                    headers: {"X-CSRF-Token": session.csrf_token,
                              "Content-Type": "application/json"},
                    body: JSON.stringify({password: "viewer-sim", comment: "by hand", to: "op1",
                                          roles: ["admin"], username: "x1", duration_s: 60}),
                });
                answers.push([method, path, response.status]);
            }
            return answers;
        }""",
        _by_hand_paths("V-1", approval["id"]),
    )
    assert len(refused) >= 25
    assert [answer for answer in refused if answer[2] != 403] == []
    # Nothing changed: the job still waits, the approval is still pending, the alarm unacked.
    assert op1.get("/api/jobs/V-1").json()["state"] == "AllowedToStart"
    assert any(a["id"] == approval["id"] for a in op1.get("/api/approvals").json())
    door = next(a for a in op1.get("/api/alarms").json() if a["key"] == "safety.guard_door_open")
    assert door["state"] == "unack_active"
    running_cell.mockplc("clear", "guard-open")
