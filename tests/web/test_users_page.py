"""The users page of a real `cell run --sim` in Debian's Chromium: the admin adds a user with the
form and disables another through the confirming dialog; a viewer has no Users link and is
refused the page. Without a single console error (CSP violations are errors)."""

from __future__ import annotations

import pytest
from playwright.async_api import Browser, Page, expect

from tests.conftest import VIEWPORT, RunningCell
from tests.web.browser_support import collect_errors

pytestmark = pytest.mark.timeout(60)


async def _log_in(page: Page, base_url: str, username: str, password: str) -> None:
    await page.goto(base_url + "/login")
    await page.locator("#username").fill(username)
    await page.locator("#password").fill(password)
    await page.locator("#login-submit").click()
    await expect(page).to_have_url(base_url + "/")


async def test_the_admin_adds_and_disables_users_and_a_viewer_has_no_access(
    running_cell: RunningCell, browser: Browser, page: Page
) -> None:
    base_url = running_cell.base_url
    errors = collect_errors(page)
    await _log_in(page, base_url, "admin", "admin-sim")
    await page.locator("#nav-users").click()
    await expect(page).to_have_url(base_url + "/users")
    await expect(page.locator("#nav-users")).to_have_attribute("aria-current", "page")
    own = page.locator('tr[data-username="admin"]')
    await expect(own.locator("th")).to_have_text("admin (you)")
    await expect(own.locator("button[data-action='disable']")).to_have_count(0)

    # A too-short password is named next to the field; then frank is added.
    form = page.locator("#add-form")
    await page.locator("#add-username").fill("frank")
    await form.locator("input[name='roles'][value='operator']").check()
    await page.locator("#add-password").fill("short")
    await page.locator("#add-submit").click()
    await expect(page.locator("#error-password")).to_contain_text("at least 8 characters")
    await expect(page.locator("#add-password")).to_have_attribute("aria-invalid", "true")
    await page.locator("#add-password").fill("frank-pass-1")
    await page.locator("#add-submit").click()
    await expect(page.locator("#add-result")).to_contain_text("user 'frank' added (operator)")
    frank = page.locator('tr[data-username="frank"]')
    await expect(frank.locator(".user-roles")).to_have_text("operator")
    await expect(frank.locator(".user-state")).to_have_text("Enabled")

    # Disabling op2 says what will happen and waits for the confirmation.
    op2 = page.locator('tr[data-username="op2"]')
    await op2.locator("button[data-action='disable']").click()
    await expect(page.locator("#user-dialog")).to_be_visible()
    await expect(page.locator("#user-dialog-effect")).to_contain_text(
        "op2 can no longer log in, and every session of op2 ends now."
    )
    await page.locator("#user-dialog-confirm").click()
    await expect(page.locator("#user-dialog")).to_be_hidden()
    await expect(op2.locator(".user-state")).to_have_text("Disabled")
    await expect(page.locator("#users-result")).to_contain_text("user 'op2' disabled")
    await expect(op2.locator("button[data-action='enable']")).to_be_visible()
    # Chromium logs the refused short password (422) it was made to send; nothing else.
    assert [e for e in errors if "422" not in e] == []

    # A viewer sees no Users link, and the page itself is refused by role.
    context = await browser.new_context(viewport=VIEWPORT)
    try:
        viewer = await context.new_page()
        await _log_in(viewer, base_url, "viewer", "viewer-sim")
        await expect(viewer.locator("nav.pages a#nav-status")).to_be_visible()
        await expect(viewer.locator("#nav-users")).to_have_count(0)
        answer = await viewer.goto(base_url + "/users")
        assert answer is not None and answer.status == 403
        await expect(viewer.locator("body")).to_contain_text("may not do this; it needs admin")
    finally:
        await context.close()
