"""The cell's programs in the console: `GET /api/programs`, the job form's picker offering them by
name, every program number shown with its name, and the leases' time left counting down (in
Debian's Chromium against the console on fakes)."""

from __future__ import annotations

import dataclasses
import re
import time

import httpx
import pytest
from fastapi import FastAPI
from playwright.async_api import Page, expect

from cell._approvaltypes import LeaseInfo
from cell._jobtypes import JobState, JobSubstate
from tests.web.browser_support import collect_errors, log_in
from tests.web.web_support import (
    LoggedIn,
    RunningConsole,
    Services,
    approval_record,
    job_status,
)

pytestmark = pytest.mark.timeout(60)

PICKER = [
    "Choose a program",
    "1 — pick-and-place",
    "2 — palletize",
    "3 — machine-tend",
    "4 — inspect",
    "5 — deburr",
    "6 — long-weld",
]


async def test_any_console_role_reads_the_cells_programs(viewer: LoggedIn) -> None:
    response = await viewer.get("/api/programs")
    assert response.status_code == 200
    assert response.json() == [
        {"number": 1, "name": "pick-and-place", "cycle_s": 1.0},
        {"number": 2, "name": "palletize", "cycle_s": 2.0},
        {"number": 3, "name": "machine-tend", "cycle_s": 3.0},
        {"number": 4, "name": "inspect", "cycle_s": 1.5},
        {"number": 5, "name": "deburr", "cycle_s": 5.0},
        {"number": 6, "name": "long-weld", "cycle_s": 30.0},
    ]


async def test_the_programs_need_a_session(client: httpx.AsyncClient) -> None:
    assert (await client.get("/api/programs")).status_code == 401


async def test_a_console_given_no_programs_says_so(app: FastAPI, viewer: LoggedIn) -> None:
    del app.state.programs
    response = await viewer.get("/api/programs")
    assert response.status_code == 503
    assert response.json() == {"error": "the console was not given the cell's programs"}


async def test_the_job_form_offers_the_programs_by_name(
    running_console: RunningConsole, services: Services, page: Page
) -> None:
    errors = collect_errors(page)
    services.jobs.put(job_status("J1", JobState.RUNNING, program=2))
    services.jobs.put(job_status("J4", JobState.INTERRUPTED, JobSubstate.HELD, program=6))
    await services.clock.advance(1.0)  # the console's job watcher reads the list again
    await log_in(page, running_console.base_url, "op1")
    await page.goto(running_console.base_url + "/jobs")
    picker = page.locator("#job-program")
    await expect(picker.locator("option")).to_have_text(PICKER)
    await expect(page.locator('tr[data-job-id="J1"] .job-program')).to_have_text("2 — palletize")

    # No program chosen: said at the picker, nothing is sent.
    await page.locator("#job-id").fill("J2")
    await page.locator("#job-runs").fill("3")
    await page.locator("#create-submit").click()
    await expect(page.locator("#error-program")).to_have_text("Program: choose the program to run")
    await expect(picker).to_have_attribute("aria-invalid", "true")
    assert services.jobs.changes == []

    await picker.select_option(label="5 — deburr")
    await page.locator("#create-submit").click()
    await expect(page.locator("#create-result")).to_contain_text("Job J2 created")
    [submitted] = services.jobs.changes
    assert submitted.args[1].program == 5  # the order as the jobs service got it
    await expect(page.locator('tr[data-job-id="J2"] .job-program')).to_have_text("5 — deburr")
    await expect(picker).to_have_value("")  # the form starts over

    # A program the jobs service refuses is named at the picker.
    await page.locator("#job-id").fill("J3")
    await picker.select_option(label="6 — long-weld")
    await page.locator("#create-submit").click()
    await expect(page.locator("#error-program")).to_have_text("Program: program 6 is not known")
    await expect(picker).to_have_attribute("aria-invalid", "true")

    # The detail and the confirmations name the program too.
    await page.locator('tr[data-job-id="J1"] .job-open').click()
    await expect(page.locator("#detail-facts")).to_contain_text("Program2 — palletize")
    await page.locator("tr[data-job-id='J4'] button[data-control='resume']").click()
    await expect(page.locator("#confirm-text")).to_have_text(
        "Resume job J4? The robot continues program 6 (long-weld); after a safety trip the job "
        "first waits for a fresh approval."
    )
    await page.locator("#confirm-no").click()
    assert [e for e in errors if "422" not in e] == []


def _lease(approval_id: str, left_s: float) -> LeaseInfo:
    # The browser counts down on its own clock, so the expiry is real time, not the fake's.
    return LeaseInfo(
        lease_id="L6",
        approval_id=approval_id,
        program=6,
        cycles_allowed=3,
        expires_at_ns=time.time_ns() + round(left_s * 1e9),
        holder="jobs (for op1)",
    )


async def test_the_approvals_page_names_programs_and_counts_a_lease_down(
    running_console: RunningConsole, services: Services, page: Page
) -> None:
    errors = collect_errors(page)
    services.desk.records["A1"] = approval_record("A1")  # program 3, 10 runs
    services.desk.lease_list["L6"] = _lease("A6", 195)
    await log_in(page, running_console.base_url, "op2")
    await page.goto(running_console.base_url + "/approvals")

    item = page.locator('li[data-approval-id="A1"]')
    await expect(item.locator("dd").first).to_have_text("3 — machine-tend")
    await item.locator(".sign-open").click()
    await expect(page.locator("#sign-what")).to_contain_text("program 3 — machine-tend, 10 times")
    await expect(page.locator("#sign-effect")).to_have_text(
        "Program 3 (machine-tend) will be selected and run 10 times (job J1)."
    )
    await page.locator("#sign-cancel").click()

    lease = page.locator('li[data-lease-id="L6"]')
    await expect(lease.locator("h3")).to_have_text("Lease L6 · program 6 — long-weld")
    left = lease.locator(".lease-left")
    await expect(left).to_have_text(re.compile(r"^3 min 1[0-5] s$"))
    first = await left.text_content()
    await expect(left).not_to_have_text(first or "", timeout=3000)  # it counts down by itself

    # The cycle held through it: the lifetime stands still, and the page says so.
    services.desk.lease_list["L6"] = dataclasses.replace(services.desk.lease_list["L6"], held=True)
    await services.clock.advance(1.0)  # the console's lease watcher reads the list again
    await expect(left).to_have_text(re.compile(r"^held \(3 min \d+ s left once resumed\)$"))
    await expect(left).to_have_attribute("data-held", "true")
    assert errors == []
