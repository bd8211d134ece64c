"""Helpers for the console's browser tests: console errors and logging in through the page."""

from __future__ import annotations

from playwright.async_api import ConsoleMessage, Page, expect


def collect_errors(page: Page) -> list[str]:
    """Every console error and uncaught page error from now on (CSP violations are errors)."""
    errors: list[str] = []

    def on_console(message: ConsoleMessage) -> None:
        if message.type == "error":
            errors.append(message.text)

    page.on("console", on_console)
    page.on("pageerror", lambda error: errors.append(f"page error: {error}"))
    return errors


async def log_in(page: Page, base_url: str, user: str, password: str = "") -> None:
    """Log in on the login page (the sim password `<user>-sim` unless given) and land on `/`."""
    await page.goto(base_url + "/login")
    await page.locator("#username").fill(user)
    await page.locator("#password").fill(password or f"{user}-sim")
    await page.locator("#login-submit").click()
    await expect(page).to_have_url(base_url + "/")
