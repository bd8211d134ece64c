"""The drives in the console of a real `cell run --sim` (the mock's two CiA 402 drives on its
socketcand bus, the CANopen gateway, the jobs and approval services), over HTTP and in
Debian's Chromium:

- `GET /api/drives` shows both drives operational and Switch on disabled at start; a viewer may
  read but not ask; an unknown drive is a 404 naming the drives; an operator's enable request is
  a 202 whose approval waits on /api/approvals.
- The issue's must-hold: an operator asks "Enable" for the conveyor on the Drives panel, a second
  person approves it on the approvals page, and the panel shows "Operation enabled".
- `drive-emcy gripper code=0x2310` on the mock: the panel shows the EMCY's text and code.

One cell for the module (tests leave it safe and running, the drives healthy).
"""

from __future__ import annotations

import re
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager

import pytest
from playwright.async_api import Browser, BrowserContext, Page, expect

from tests.conftest import VIEWPORT, RunningCell, make_sim_settings, start_cell, wait_for
from tests.web.browser_support import collect_errors, log_in

pytestmark = pytest.mark.timeout(180)

# The gateway pushes on change and every 0.1 s; the panel re-reads every 0.25 s. Generous for
# two cores shared with other cells and Chromium.
LIVE_MS = 5000


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One simulated cell (its mock's CAN bus on a free port, as every test cell's)."""
    folder = tmp_path_factory.mktemp("drives")
    settings = make_sim_settings(folder / "state")
    # Two cores shared with Chromium and other cells stall for a few hundred ms at times: a
    # 300 ms heartbeat timeout would latch a heartbeat loss the test did not ask for (seen).
    config = folder / "cell.toml"
    config.write_text("[canopen]\nheartbeat_timeout_ms = 1500\ndata_age_limit_ms = 1000\n")
    with start_cell(settings, folder / "cell-run.log", ["--config", str(config)]) as running:
        wait_for(lambda: running.status()["safety"]["ok"], 20, what="a safe cell")
        viewer = running.client()
        wait_for(
            lambda: all(d["healthy"] for d in viewer.get("/api/drives").json()["drives"]),
            20,
            what="both drives healthy",
        )
        yield running


def _drives(cell: RunningCell) -> dict[str, dict[str, object]]:
    answer = cell.client().get("/api/drives").json()
    assert answer["live"] is True and answer["bus_up"] is True, answer
    return {drive["name"]: drive for drive in answer["drives"]}


def test_both_drives_are_operational_and_switch_on_disabled_at_start(cell: RunningCell) -> None:
    drives = _drives(cell)

    assert sorted(drives) == ["conveyor", "gripper"]
    for name, node_id in (("conveyor", 2), ("gripper", 3)):
        drive = drives[name]
        assert drive["node_id"] == node_id
        assert drive["present"] is True and drive["heartbeat_fresh"] is True
        assert (drive["nmt"], drive["nmt_text"]) == ("operational", "Operational")
        assert drive["state_text"] == "Switch on disabled"
        assert isinstance(drive["heartbeat_age_ms"], int)
        assert drive["actions"] == ["enable"]


def test_a_viewer_reads_the_drives_and_may_not_ask(cell: RunningCell) -> None:
    viewer = cell.client()
    assert viewer.get("/api/drives").status_code == 200
    for path in ("enable", "disable", "fault-reset"):
        response = viewer.post(f"/api/drives/conveyor/{path}")
        assert response.status_code == 403, response.text
        assert "may not do this" in response.json()["error"]
    pending = viewer.get("/api/approvals").json()
    assert [a for a in pending if a.get("drive")] == []


def test_an_unknown_drive_is_404_naming_the_drives(cell: RunningCell) -> None:
    response = cell.client("op1", "op1-sim").post("/api/drives/spindle/fault-reset")

    assert response.status_code == 404
    assert response.json() == {
        "error": "there is no drive named 'spindle' (the drives: conveyor, gripper)"
    }


def test_an_operators_enable_request_waits_for_approval(cell: RunningCell) -> None:
    response = cell.client("op1", "op1-sim").post("/api/drives/gripper/enable")

    assert response.status_code == 202, response.text
    asked = response.json()
    assert asked["drive"] == "gripper" and asked["action"] == "enable"
    assert "waiting for a second person's approval" in asked["detail"]
    pending = {a["id"]: a for a in cell.client().get("/api/approvals").json()}
    approval = pending[asked["approval_id"]]
    assert approval["action"] == "drive_enable"
    assert approval["drive"] == "gripper"
    assert approval["requested_by"] == "op1" and approval["requested_via"] == "web"
    assert approval["state"] == "pending"
    # Nothing moved: the gripper waits, disabled, for a signature.
    assert _drives(cell)["gripper"]["state_text"] == "Switch on disabled"


@asynccontextmanager
async def _person(
    browser: Browser, base_url: str, user: str, to: str
) -> AsyncIterator[tuple[Page, list[str]]]:
    context: BrowserContext = await browser.new_context(viewport=VIEWPORT)
    try:
        page = await context.new_page()
        errors = collect_errors(page)
        await log_in(page, base_url, user)
        if to != "/":
            await page.goto(base_url + to)
        await expect(page.locator("body")).to_have_attribute("data-connection", "live")
        yield page, errors
        # As a person leaves the console: the session ends, and with it a control seat held.
        await page.locator("#logout").click()
        await expect(page).to_have_url(base_url + "/login")
    finally:
        await context.close()


async def _sign_when_safe(approver: Page) -> None:
    """Approve in the open dialog once the cell is safe. A PLC read that fails on these loaded
    cores makes safety not ok for a moment; the approval service then refuses, the request
    stays pending, and the approver signs again once safe, as a person would (at most thrice)."""
    banner = approver.locator("#safety-banner")
    for _ in range(3):
        await expect(banner).to_have_attribute("data-ok", "true", timeout=LIVE_MS)
        await approver.locator("#sign-password").fill("op2-sim")
        await approver.locator("#sign-confirm").click()
        signed = approver.locator("#sign-result").filter(has_text="Approved by you")
        refused = approver.locator("#sign-error").filter(has_text="safety is not ok")
        await expect(signed.or_(refused)).to_be_visible(timeout=LIVE_MS)
        if await signed.is_visible():
            return
    raise AssertionError("the approval service refused three times: the cell was not safe")


async def test_an_enable_asked_on_the_panel_and_approved_by_another_shows_operation_enabled(
    cell: RunningCell, browser: Browser
) -> None:
    async with (
        _person(browser, cell.base_url, "op1", "/") as (operator, operator_errors),
        _person(browser, cell.base_url, "op2", "/approvals") as (approver, approver_errors),
    ):
        conveyor = operator.locator('li.drive[data-drive="conveyor"]')
        await expect(conveyor.locator('dd[data-fact="nmt"]')).to_have_text("Operational")
        await expect(conveyor.locator('dd[data-fact="state"]')).to_have_text("Switch on disabled")
        gripper = operator.locator('li.drive[data-drive="gripper"]')
        await expect(gripper.locator('dd[data-fact="state"]')).to_have_text("Switch on disabled")

        await conveyor.locator('button[data-action="enable"]').click()
        result = conveyor.locator(".drive-result")
        await expect(result).to_contain_text("waiting for a second person's approval")
        found = re.search(r"approval (\S+)\)", await result.inner_text())
        assert found is not None
        approval_id = found.group(1)

        # The card says what waits, so nobody asks twice.
        await expect(conveyor.locator(".drive-pending")).to_have_text(
            f"Waiting for approval: Enable asked by op1 (approval {approval_id})",
            timeout=LIVE_MS,
        )

        item = approver.locator(f'li[data-approval-id="{approval_id}"]')
        await expect(item).to_contain_text("Enable a drive · conveyor", timeout=LIVE_MS)
        await expect(item).to_contain_text("op1 (via web)")
        await approver.locator("#seat-take").click()
        await expect(approver.locator("#seat-text")).to_contain_text("You have control")
        await item.locator(".sign-open").click()
        await expect(approver.locator("#sign-effect")).to_contain_text(
            "Drive conveyor will be brought to Operation enabled"
        )
        await _sign_when_safe(approver)

        await expect(conveyor.locator('dd[data-fact="state"]')).to_have_text(
            "Operation enabled", timeout=LIVE_MS
        )
        await expect(conveyor.locator(".drive-condition")).to_have_text("Enabled")
        await expect(conveyor.locator(".drive-pending")).to_be_hidden()
        await expect(result).to_have_text(
            f"Enable (approval {approval_id}) no longer waits: see the approvals page for how "
            "it was decided."
        )
        await expect(conveyor.locator('button[data-action="disable"]')).to_be_enabled()
        await operator.screenshot(path="/tmp/drives-panel-enabled.png", full_page=True)
        assert operator_errors == [] and approver_errors == []
    assert _drives(cell)["conveyor"]["state_text"] == "Operation enabled"


async def test_an_emcy_on_the_gripper_shows_its_text_and_code(
    cell: RunningCell, browser: Browser
) -> None:
    async with _person(browser, cell.base_url, "viewer", "/") as (page, errors):
        gripper = page.locator('li.drive[data-drive="gripper"]')
        await expect(gripper.locator('dd[data-fact="emcy"]')).to_have_text("none")

        injected = cell.mockplc("inject", "drive-emcy", "gripper", "code=0x2310")
        assert injected.returncode == 0, injected.stderr

        emcy = gripper.locator('dd[data-fact="emcy"]')
        await expect(emcy).to_contain_text("over-current", ignore_case=True, timeout=LIVE_MS)
        await expect(emcy).to_contain_text("code 0x2310")
        await expect(gripper.locator('dd[data-fact="state"]')).to_have_text("Fault")
        await expect(gripper.locator(".drive-condition")).to_have_text("Fault")
        await expect(gripper).to_have_attribute("data-abnormal", "true")
        await page.screenshot(path="/tmp/drives-panel-emcy.png", full_page=True)
        assert errors == []
    cleared = cell.mockplc("clear", "drive-emcy")
    assert cleared.returncode == 0, cleared.stderr


async def test_a_fault_reset_asked_on_the_panel_and_approved_brings_the_gripper_back(
    cell: RunningCell, browser: Browser
) -> None:
    async with (
        _person(browser, cell.base_url, "op1", "/") as (operator, operator_errors),
        _person(browser, cell.base_url, "op2", "/approvals") as (approver, approver_errors),
    ):
        gripper = operator.locator('li.drive[data-drive="gripper"]')
        # Left faulted by the EMCY above, its cause cleared on the mock.
        await expect(gripper.locator('dd[data-fact="state"]')).to_have_text("Fault")
        await expect(gripper.locator('button[data-action="enable"]')).to_be_disabled()

        await gripper.locator('button[data-action="fault_reset"]').click()
        result = gripper.locator(".drive-result")
        await expect(result).to_contain_text("Fault reset asked (approval ")
        found = re.search(r"approval (\S+)\)", await result.inner_text())
        assert found is not None
        item = approver.locator(f'li[data-approval-id="{found.group(1)}"]')
        await expect(item).to_contain_text("Reset a drive's fault · gripper", timeout=LIVE_MS)
        await approver.locator("#seat-take").click()
        await expect(approver.locator("#seat-text")).to_contain_text("You have control")
        await item.locator(".sign-open").click()
        await expect(approver.locator("#sign-effect")).to_contain_text(
            "The fault of drive gripper will be reset"
        )
        await _sign_when_safe(approver)

        await expect(gripper.locator('dd[data-fact="state"]')).to_have_text(
            "Switch on disabled", timeout=LIVE_MS
        )
        await expect(gripper.locator(".drive-condition")).to_have_text("Disabled")
        await expect(gripper).to_have_attribute("data-abnormal", "false")
        await expect(gripper.locator('button[data-action="enable"]')).to_be_enabled()
        assert operator_errors == [] and approver_errors == []
