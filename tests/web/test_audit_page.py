"""The audit page of a real `cell run --sim` in Debian's Chromium: a viewer (how an auditor reads)
finds what op1 did, verifies the ledger and downloads the search as CSV; on the panel in both
orientations, without a single console error (CSP violations are errors)."""

from __future__ import annotations

import csv
import io
import re

import pytest
from playwright.async_api import Page, ViewportSize, expect

from tests.conftest import RunningCell, wait_for
from tests.web.browser_support import collect_errors

pytestmark = pytest.mark.timeout(90)

PORTRAIT = ViewportSize(width=800, height=1280)
# The panel's local time, as every console page writes it.
LOCAL_TIME = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d$")


async def _fits_the_width(page: Page) -> bool:
    return bool(
        await page.evaluate("document.documentElement.scrollWidth <= window.innerWidth + 1")
    )


async def test_a_viewer_finds_what_op1_did_verifies_and_exports(
    running_cell: RunningCell, page: Page
) -> None:
    op1 = running_cell.client("op1", "op1-sim")
    created = op1.post("/api/jobs", json={"id": "PAGE-1", "program": 3, "runs_planned": 2})
    assert created.status_code == 201, created.text
    viewer_api = running_cell.client()
    wait_for(
        lambda: viewer_api.get("/api/audit", params={"action": "job.store"}).json(),
        10,
        what="the job in the ledger",
    )
    base_url = running_cell.base_url
    errors = collect_errors(page)

    await page.goto(base_url + "/audit")
    await expect(page).to_have_url(base_url + "/login")
    await page.locator("#username").fill("viewer")
    await page.locator("#password").fill("viewer-sim")
    await page.locator("#login-submit").click()
    await expect(page).to_have_url(base_url + "/")
    await page.locator("#nav-audit").click()
    await expect(page).to_have_url(base_url + "/audit")
    await expect(page.locator("#nav-audit")).to_have_attribute("aria-current", "page")

    # Search by person: op1's login and the job op1 stored, with its details in words.
    await page.locator("#audit-person").fill("op1")
    await page.locator("#audit-search").click()
    rows = page.locator("#audit-rows tr")
    await expect(rows.locator(".audit-person")).to_have_text(["op1", "op1"])
    await expect(rows.locator(".audit-action")).to_have_text(["job.store", "identity.login"])
    store = rows.nth(0)
    await expect(store.locator(".audit-details")).to_contain_text("job_order_id: PAGE-1")
    await expect(store.locator(".audit-details")).to_contain_text("program: 3")
    await expect(store.locator(".audit-result")).to_have_text("ok")
    await expect(store.locator(".audit-source")).to_have_text(" via jobs")
    await expect(store.locator(".audit-time")).to_have_text(LOCAL_TIME)

    # The export link carries the search; what it downloads is that search as CSV.
    async with page.expect_download() as download_info:
        await page.locator("#export-csv").click()
    download = await download_info.value
    assert download.suggested_filename.startswith("audit-ledger-")
    assert download.suggested_filename.endswith(".csv")
    path = await download.path()
    table = list(csv.DictReader(io.StringIO(path.read_text())))
    assert [row["action"] for row in table] == ["job.store", "identity.login"]
    assert {row["person"] for row in table} == {"op1"}

    # Verify: intact, in words, with the number of entries.
    await page.locator("#audit-verify").click()
    await expect(page.locator("#verify-intact")).to_have_text(
        re.compile(r"^Ledger intact: \d+ entries$")
    )
    await expect(page.locator("#verify-broken")).to_be_hidden()

    # The portrait panel: nothing wider than the screen, the buttons still large to touch.
    await page.set_viewport_size(PORTRAIT)
    assert await _fits_the_width(page)
    for button in ("#audit-search", "#audit-verify", "#export-csv"):
        box = await page.locator(button).bounding_box()
        assert box is not None and box["height"] >= 44, button
    await page.set_viewport_size({"width": 1280, "height": 800})
    assert await _fits_the_width(page)
    assert errors == []
