"""The console of a real `cell run --sim` in Debian's Chromium: mock PLC → gateway → web → page."""

from __future__ import annotations

import asyncio

import pytest
from playwright.async_api import ConsoleMessage, Page, expect

from tests.conftest import RunningCell

pytestmark = pytest.mark.timeout(120)


async def _mockplc(cell: RunningCell, *args: str) -> None:
    result = await asyncio.to_thread(cell.mockplc, *args)
    assert result.returncode == 0, result.stderr


async def _log_in_as_viewer(cell: RunningCell, page: Page) -> None:
    # The sim identity store's viewer account; the identity service checks the password.
    await page.goto(cell.base_url + "/")
    await expect(page).to_have_url(cell.base_url + "/login")
    await page.locator("#username").fill("viewer")
    await page.locator("#password").fill("viewer-sim")
    await page.locator("#login-submit").click()
    await expect(page).to_have_url(cell.base_url + "/")


async def test_the_page_turns_not_safe_on_an_estop_and_back_after_the_reset(
    running_cell: RunningCell, page: Page
) -> None:
    errors: list[str] = []

    def on_console(message: ConsoleMessage) -> None:
        if message.type == "error":
            errors.append(message.text)

    page.on("console", on_console)
    await _log_in_as_viewer(running_cell, page)
    await expect(page.locator("#not-safety-notice")).to_contain_text("not a safety function")
    await expect(page.locator("#safety-state")).to_have_text("SAFE", timeout=10_000)
    await expect(page.locator("#link")).to_have_attribute("data-up", "true")

    await _mockplc(running_cell, "inject", "estop")
    await expect(page.locator("#safety-state")).to_have_text("NOT SAFE", timeout=2_000)
    await expect(page.locator("#safety-reasons")).to_contain_text("Emergency stop pressed")
    await expect(page.locator("#stop-cause")).to_contain_text("stop", ignore_case=True)

    await _mockplc(running_cell, "clear", "estop")
    await expect(page.locator("#safety-reasons")).to_contain_text("Safety reset required")
    await expect(page.locator("#safety-state")).to_have_text("NOT SAFE")
    await _mockplc(running_cell, "inject", "safety-reset")
    await expect(page.locator("#safety-state")).to_have_text("SAFE", timeout=2_000)
    assert errors == []


async def test_the_page_says_unknown_when_the_gateway_dies(
    running_cell: RunningCell, page: Page
) -> None:
    import os
    import signal

    await _log_in_as_viewer(running_cell, page)
    await expect(page.locator("#safety-state")).to_have_text("SAFE", timeout=10_000)
    gateway = running_cell.run_info()["services"]["gateways.plc"]["pid"]  # type: ignore[index]
    os.kill(gateway, signal.SIGKILL)
    # Fails closed while the gateway is down: the console has no safety state, so it says
    # UNKNOWN (not a known NOT SAFE), and why; then it comes back by itself.
    await expect(page.locator("#safety-state")).to_have_text("UNKNOWN", timeout=3_000)
    await expect(page.locator("#safety-reasons")).to_contain_text(
        "No current safety state from the PLC gateway"
    )
    await expect(page.locator("#safety-state")).to_have_text("SAFE", timeout=15_000)
