"""The console's must-holds, each in Debian's Chromium against a real `cell run --sim`:

- op1 creates and starts a job; op2, already on the approvals page in a second browser, sees the
  request appear within a second without reloading, takes the control seat and approves; both
  pages show the job running and then ended with runs and parts, and neither page was reloaded.
- A guard door opened during a run turns the safety banner of both pages unsafe with "Guard door
  open" within a second and suspends the job; the alarm is in the active list, an operator
  acknowledges it and the journal names them.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest
from playwright.async_api import Browser, BrowserContext, Page, expect

from tests.conftest import VIEWPORT, RunningCell, wait_for
from tests.web.browser_support import collect_errors, log_in

pytestmark = pytest.mark.timeout(120)

# "Within 1 s" of the must-hold, measured by the browser's own waiting.
LIVE_MS = 1000


@asynccontextmanager
async def _person(
    browser: Browser, base_url: str, user: str, to: str
) -> AsyncIterator[tuple[Page, list[str]]]:
    """A browser context of the person's own, logged in, on page `to`, marked against reloads."""
    context: BrowserContext = await browser.new_context(viewport=VIEWPORT)
    try:
        page = await context.new_page()
        errors = collect_errors(page)
        await log_in(page, base_url, user)
        await page.goto(base_url + to)
        await expect(page.locator("body")).to_have_attribute("data-connection", "live")
        # A reload or a navigation would lose this mark.
        await page.evaluate("window.mustHoldMark = 'not reloaded'")
        yield page, errors
    finally:
        await context.close()


async def _not_reloaded(page: Page) -> None:
    assert await page.evaluate("window.mustHoldMark") == "not reloaded"


async def _approve_with_the_seat(page: Page, job_id: str) -> None:
    item = page.locator(f'li[data-job-id="{job_id}"]')
    await page.locator("#seat-take").click()
    await expect(page.locator("#seat-text")).to_contain_text("You have control")
    await item.locator(".sign-open").click()
    await page.locator("#sign-password").fill("op2-sim")
    await page.locator("#sign-confirm").click()
    await expect(page.locator("#sign-result")).to_contain_text("Approved by you")
    await expect(item).to_have_count(0)


async def _create_and_start(page: Page, job_id: str, program: int, runs: int) -> None:
    await page.locator("#job-id").fill(job_id)
    await page.locator("#job-program").select_option(str(program))
    await page.locator("#job-runs").fill(str(runs))
    await page.locator("#job-start").check()
    await page.locator("#create-submit").click()
    await expect(page.locator("#create-result")).to_contain_text(f"Job {job_id} created")


async def test_a_job_asked_in_one_browser_is_approved_live_in_another(
    running_cell: RunningCell, browser: Browser
) -> None:
    base_url = running_cell.base_url
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="a safe cell")
    async with (
        _person(browser, base_url, "op2", "/approvals") as (approver, approver_errors),
        _person(browser, base_url, "op1", "/jobs") as (requester, requester_errors),
    ):
        await expect(approver.locator("#queue-empty")).to_be_visible()

        await _create_and_start(requester, "M-1", program=3, runs=2)
        item = approver.locator('li[data-job-id="M-1"]')
        await expect(item).to_contain_text("Run a program · job M-1", timeout=LIVE_MS)
        await expect(item).to_contain_text("op1 (via web)")

        await _approve_with_the_seat(approver, "M-1")

        row = requester.locator('tr[data-job-id="M-1"]')
        await expect(row.locator(".job-state")).to_have_text("Running", timeout=10_000)
        for page in (requester, approver):
            strip = page.locator("#job-strip")
            await expect(strip).to_contain_text("Job M-1: Running", timeout=5_000)
        for page in (requester, approver):
            strip = page.locator("#job-strip")
            await expect(strip).to_contain_text("Job M-1: Ended, successful", timeout=20_000)
            await expect(strip).to_contain_text("runs 2 of 2")
        await expect(row.locator(".job-state")).to_have_text("Ended")
        await expect(row.locator(".job-runs")).to_have_text("2 / 2")
        # The parts the pages show are the PLC's own counters for this job.
        job = running_cell.client().get("/api/jobs/M-1").json()
        assert job["parts_good"] + job["parts_bad"] > 0
        parts = f"parts {job['parts_good']} good, {job['parts_bad']} bad"
        for page in (requester, approver):
            await expect(page.locator("#job-strip")).to_contain_text(parts)
        await expect(row).to_contain_text(f"{job['parts_good']} / {job['parts_bad']}")

        await _not_reloaded(requester)
        await _not_reloaded(approver)
        assert approver_errors == []
        assert requester_errors == []


async def test_a_guard_door_opened_in_a_run_shows_everywhere_and_is_acknowledged(
    running_cell: RunningCell, browser: Browser
) -> None:
    base_url = running_cell.base_url
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="a safe cell")
    async with (
        _person(browser, base_url, "op2", "/approvals") as (approver, approver_errors),
        _person(browser, base_url, "op1", "/jobs") as (operator, operator_errors),
    ):
        await _create_and_start(operator, "G-1", program=1, runs=50)
        await expect(approver.locator('li[data-job-id="G-1"]')).to_be_visible(timeout=LIVE_MS)
        await _approve_with_the_seat(approver, "G-1")
        row = operator.locator('tr[data-job-id="G-1"]')
        await expect(row.locator(".job-state")).to_have_text("Running", timeout=10_000)
        for page in (operator, approver):
            await expect(page.locator("#safety-banner")).to_have_attribute("data-ok", "true")

        running_cell.mockplc("inject", "guard-open")

        for page in (operator, approver):
            banner = page.locator("#safety-banner")
            await expect(banner).to_have_attribute("data-ok", "false", timeout=LIVE_MS)
            await expect(banner.locator("#banner-state")).to_have_text("NOT SAFE")
            await expect(banner.locator("#banner-reasons")).to_contain_text(
                "Guard door open", timeout=LIVE_MS
            )
        await expect(row.locator(".job-state")).to_have_text("Interrupted", timeout=5_000)
        await expect(row.locator(".job-substate")).to_have_text("Suspended")
        await expect(approver.locator("#job-strip")).to_contain_text(
            "Job G-1: Interrupted (Suspended)"
        )

        # The alarm is in the active list; op1 acknowledges it there, and the journal says who.
        await operator.locator("#nav-alarms").click()
        alarm = operator.locator('#alarm-rows tr[data-alarm-key="safety.guard_door_open"]')
        await expect(alarm).to_be_visible(timeout=5_000)
        await expect(alarm).to_contain_text("Guard door open")
        await expect(alarm).to_have_attribute("data-state", "unack_active")
        await alarm.locator('button[data-action="ack"]').click()
        await operator.locator("#action-confirm").click()
        await expect(operator.locator("#action-result")).to_contain_text("by you")
        await expect(alarm).to_have_attribute("data-state", "ack_active")
        await operator.locator("#journal-key").fill("safety.guard_door_open")
        await operator.locator("#journal-submit").click()
        acked = operator.locator('#journal-rows tr[data-alarm-key="safety.guard_door_open"]')
        await expect(acked.filter(has_text="op1")).not_to_have_count(0)

        running_cell.mockplc("clear", "guard-open")
        await _not_reloaded(approver)
        assert approver_errors == []
        assert operator_errors == []
