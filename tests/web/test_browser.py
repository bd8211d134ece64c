"""The console in Debian's Chromium: log in through the login page, see the state, follow a
change, say so when the connection is lost, and log out; without a single console error (CSP
violations are errors)."""

from __future__ import annotations

from playwright.async_api import Page, expect

from tests.web.browser_support import collect_errors
from tests.web.web_support import Feeds, RunningConsole, estop_snapshot

SCREENSHOT = "/tmp/status.png"
LOGIN_SCREENSHOT = "/tmp/login.png"
TIMEOUT_MS = 5000


async def _log_in(page: Page, base_url: str, username: str, password: str) -> None:
    await page.goto(base_url + "/")
    # No session: the overview sends the browser to the login page.
    await expect(page).to_have_url(base_url + "/login")
    await page.locator("#username").fill(username)
    await page.locator("#password").fill(password)
    await page.locator("#login-submit").click()


async def test_status_page_follows_an_estop_and_a_lost_connection(
    running_console: RunningConsole, feeds: Feeds, page: Page
) -> None:
    errors = collect_errors(page)
    base_url = running_console.base_url

    await _log_in(page, base_url, "viewer", "not-the-password")
    await expect(page.locator("#login-error")).to_have_text("wrong user name or password")
    await expect(page).to_have_url(base_url + "/login")
    await page.screenshot(path=LOGIN_SCREENSHOT, full_page=True)
    # The refused login is logged by the browser itself (a 401 resource); nothing else may be.
    assert [e for e in errors if "401" not in e] == []
    errors.clear()

    await page.locator("#password").fill("viewer-sim")
    await page.locator("#login-submit").click()
    await expect(page).to_have_url(base_url + "/")

    await expect(page.locator("#not-safety-notice")).to_have_text(
        "This console is not a safety function. The safety PLC, the robot's safety controller "
        "and the hard-wired e-stop are the safety layer."
    )
    await expect(page.locator("#user")).to_have_text("viewer")
    await expect(page.locator("#safety-state")).to_have_text("SAFE")
    await expect(page.locator("body")).to_have_attribute("data-connection", "live")
    await expect(page.locator("#connection-text")).to_have_text("Live")
    await expect(page.locator("#robot-mode")).to_have_text("Running")
    await expect(page.locator("#mode")).to_have_text("Automatic")
    await expect(page.locator("#link-state")).to_have_text("Up")

    await feeds.safety.publish(estop_snapshot())

    await expect(page.locator("#safety-state")).to_have_text("NOT SAFE", timeout=TIMEOUT_MS)
    await expect(page.locator("#safety")).to_have_attribute("data-ok", "false")
    await expect(page.locator("#safety-reasons li")).to_have_text(
        [
            "Emergency stop pressed",
            "Safety reset required (press the reset button at the cell)",
            "Safe outputs off (drive power removed)",
        ]
    )
    await expect(page.locator("#stop-cause")).to_have_text("Emergency stop")
    await page.screenshot(path=SCREENSHOT, full_page=True)
    assert errors == []

    # The server goes away with the page still open: shutdown must not wait for the stream,
    # and the page must stop claiming to know the state.
    await running_console.stop()
    await expect(page.locator("body")).to_have_attribute(
        "data-connection", "lost", timeout=TIMEOUT_MS
    )
    await expect(page.locator("#connection-text")).to_contain_text("Connection lost")
    await expect(page.locator("#safety-state")).to_have_text("UNKNOWN")
    # Failed reconnects are logged by the browser itself; nothing else may be.
    assert [e for e in errors if "ERR_CONNECTION_REFUSED" not in e] == []


async def test_log_out_ends_the_session(running_console: RunningConsole, page: Page) -> None:
    errors = collect_errors(page)
    base_url = running_console.base_url
    await _log_in(page, base_url, "op1", "op1-sim")
    await expect(page.locator("body")).to_have_attribute("data-connection", "live")

    await page.locator("#logout").click()

    await expect(page).to_have_url(base_url + "/login")
    await page.goto(base_url + "/")
    await expect(page).to_have_url(base_url + "/login")
    assert errors == []
