"""The approvals and jobs pages of a real `cell run --sim` in Debian's Chromium: op1 creates and
starts a job, may not approve it himself (four-eyes), op2 approves it in the dialog, and the job
runs to Ended; without a single console error (CSP violations are errors)."""

from __future__ import annotations

import pytest
from playwright.async_api import Browser, Page, expect

from cell._jobtypes import JobState
from tests.conftest import VIEWPORT, RunningCell
from tests.web.browser_support import collect_errors
from tests.web.web_support import RunningConsole, Services, job_status

pytestmark = pytest.mark.timeout(90)

NOTICE = (
    "This console is not a safety function. The safety PLC, the robot's safety controller "
    "and the hard-wired e-stop are the safety layer."
)


async def _log_in(page: Page, base_url: str, username: str, password: str, to: str) -> None:
    await page.goto(base_url + to)
    await expect(page).to_have_url(base_url + "/login")
    await page.locator("#username").fill(username)
    await page.locator("#password").fill(password)
    await page.locator("#login-submit").click()
    await expect(page).to_have_url(base_url + "/")
    await page.goto(base_url + to)


async def _navigation_and_notice(page: Page) -> None:
    await expect(page.locator("#not-safety-notice")).to_have_text(NOTICE)
    await expect(page.locator("nav.pages a")).to_have_text(
        ["Status", "Approvals", "Jobs", "Alarms", "Audit"]
    )


async def test_a_job_is_created_signed_by_a_second_person_and_runs_to_the_end(
    running_cell: RunningCell, browser: Browser, page: Page
) -> None:
    base_url = running_cell.base_url
    errors = collect_errors(page)

    # op1 creates P-1 on the jobs page; a wrong field is named next to the form first.
    await _log_in(page, base_url, "op1", "op1-sim", "/jobs")
    await _navigation_and_notice(page)
    await expect(page.locator("body")).to_have_attribute("data-connection", "live")
    await page.locator("#job-id").fill("P-1")
    await page.locator("#job-program").select_option(label="2 — palletize")
    await page.locator("#job-runs").fill("0")
    await page.locator("#create-submit").click()
    await expect(page.locator("#error-runs_planned")).to_contain_text("Runs:")
    await expect(page.locator("#job-runs")).to_have_attribute("aria-invalid", "true")
    await page.locator("#job-runs").fill("3")
    await page.locator("#job-start").check()
    await page.locator("#create-submit").click()
    await expect(page.locator("#create-result")).to_contain_text("Job P-1 created")
    await expect(page.locator("#error-runs_planned")).to_be_hidden()
    row = page.locator('tr[data-job-id="P-1"]')
    await expect(row.locator(".job-state")).to_have_text("AllowedToStart")
    await expect(row.locator(".job-substate")).to_have_text("Waiting")

    # The queue shows it; op1's own signature is refused by the four-eyes rule, in the dialog.
    await page.locator("#nav-approvals").click()
    await expect(page).to_have_url(base_url + "/approvals")
    await _navigation_and_notice(page)
    item = page.locator('li[data-job-id="P-1"]')
    await expect(item).to_contain_text("Run a program · job P-1", timeout=10_000)
    await expect(item).to_contain_text("op1 (via web)")
    await expect(item.locator("dd").nth(5)).to_have_text("Safe")
    await expect(item.locator("dd").nth(6)).to_have_text("Safe")
    await page.locator("#seat-take").click()
    await expect(page.locator("#seat-text")).to_contain_text("You have control")
    await item.locator(".sign-open").click()
    await expect(page.locator("#sign-effect")).to_have_text(
        "Program 2 (palletize) will be selected and run 3 times (job P-1)."
    )
    await page.locator("#meaning-reject").check()
    await expect(page.locator("#comment-need")).to_have_text("(required to reject)")
    await page.locator("#meaning-approve").check()
    await page.locator("#sign-password").fill("op1-sim")
    await page.locator("#sign-confirm").click()
    await expect(page.locator("#sign-error")).to_contain_text("four-eyes")
    await page.locator("#sign-cancel").click()
    await expect(page.locator("#sign-dialog")).to_be_hidden()

    # op2, in a browser context of their own, approves it.
    context2 = await browser.new_context(viewport=VIEWPORT)
    try:
        page2 = await context2.new_page()
        errors2 = collect_errors(page2)
        await _log_in(page2, base_url, "op2", "op2-sim", "/approvals")
        item2 = page2.locator('li[data-job-id="P-1"]')
        # Signing needs the control seat, which op1 holds: the dialog says so, op2 asks for it.
        await item2.locator(".sign-open").click()
        await expect(page2.locator("#sign-seat")).to_contain_text("take control first")
        await page2.locator("#sign-cancel").click()
        await page2.locator("#seat-ask").click()
        await expect(page.locator("#seat-requests button")).to_have_text(["Hand control to op2"])
        await page.locator("#seat-requests button").click()
        await expect(page2.locator("#seat-text")).to_contain_text("You have control")
        await expect(page.locator("#seat-text")).to_contain_text("op2 has control")
        await item2.locator(".sign-open").click()
        await expect(page2.locator("#sign-seat")).to_be_hidden()
        await page2.locator("#sign-password").fill("op2-sim")
        await expect(page2.locator("#sign-confirm")).to_have_text("Confirm: approve")
        await page2.locator("#sign-confirm").click()
        await expect(page2.locator("#sign-result")).to_contain_text(
            "Approved by you: Program 2 (palletize) will be selected and run 3 times"
        )
        await expect(item2).to_have_count(0)
        assert errors2 == []
    finally:
        await context2.close()

    # op1 watches it run and end on the jobs page.
    await page.locator("#nav-jobs").click()
    await expect(page).to_have_url(base_url + "/jobs")
    await expect(row.locator(".job-state")).to_have_text("Running", timeout=10_000)
    await expect(row.locator("button[data-control='stop']")).to_be_visible()
    await expect(row.locator(".job-state")).to_have_text("Ended", timeout=20_000)
    await expect(row.locator(".job-runs")).to_have_text("3 / 3")
    await page.screenshot(path="/tmp/jobs.png", full_page=True)
    # The refused signature and the refused create are logged by the browser itself (a 403
    # and a 422 resource); nothing else may be.
    assert [e for e in errors if "403" not in e and "422" not in e] == []


async def test_abort_asks_first_and_a_refused_program_is_named_at_its_field(
    running_console: RunningConsole, services: Services, page: Page
) -> None:
    errors = collect_errors(page)
    base_url = running_console.base_url
    services.jobs.put(job_status("J1", JobState.RUNNING))
    await services.clock.advance(1.0)  # the console's job watcher reads the list again
    await _log_in(page, base_url, "op1", "op1-sim", "/jobs")
    row = page.locator('tr[data-job-id="J1"]')
    await expect(row.locator(".job-state")).to_have_text("Running")

    await row.locator("button[data-control='abort']").click()
    await expect(page.locator("#confirm-text")).to_have_text(
        "Abort job J1? The robot stops now and the job ends (Aborted)."
    )
    await page.locator("#confirm-no").click()
    await expect(page.locator("#confirm-dialog")).to_be_hidden()
    assert services.jobs.changes == []

    await row.locator("button[data-control='abort']").click()
    await page.locator("#confirm-yes").click()
    await expect(row.locator(".job-state")).to_have_text("Aborted")
    await expect(row.locator(".job-state")).to_have_attribute("data-abnormal", "true")
    await expect(page.locator("#action-result")).to_contain_text("It is now Aborted")

    await page.locator("#job-id").fill("J2")
    # The console offers program 6; this jobs service refuses it, and says so at the picker.
    await page.locator("#job-program").select_option(label="6 — long-weld")
    await page.locator("#create-submit").click()
    await expect(page.locator("#error-program")).to_have_text("Program: program 6 is not known")
    await expect(page.locator("#job-program")).to_have_attribute("aria-invalid", "true")
    assert [e for e in errors if "422" not in e] == []


async def test_a_viewer_sees_the_lists_without_the_controls(
    running_console: RunningConsole, services: Services, page: Page
) -> None:
    errors = collect_errors(page)
    services.jobs.put(job_status("J1", JobState.RUNNING))
    await services.clock.advance(1.0)  # the console's job watcher reads the list again
    await _log_in(page, running_console.base_url, "viewer", "viewer-sim", "/jobs")
    await _navigation_and_notice(page)
    await expect(page.locator('tr[data-job-id="J1"] .job-state')).to_have_text("Running")
    await expect(page.locator("#create-form")).to_have_count(0)
    await expect(page.locator("#job-rows button.control")).to_have_count(0)
    await page.locator("#nav-approvals").click()
    await _navigation_and_notice(page)
    await expect(page.locator("#nav-approvals")).to_have_attribute("aria-current", "page")
    await page.locator("#nav-status").click()
    await _navigation_and_notice(page)
    assert errors == []
