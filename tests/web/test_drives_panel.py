"""The overview's Drives panel in Debian's Chromium, following the boards the console's feed is
given (as the CANopen gateway pushes them): unknown until something is heard, the states in
words, an EMCY with its text, code and time, a board gone stale said as "Drive state unknown",
and the buttons an operator may press (only asking) — never a console error."""

from __future__ import annotations

from playwright.async_api import Page, expect

from cell._drivetypes import DriveAction, DriveBoard
from cell._feed import Feed
from tests.web.browser_support import collect_errors, log_in
from tests.web.drive_support import both_switch_on_disabled, gripper_faulted
from tests.web.web_support import RunningConsole, Services

SCREENSHOT = "/tmp/drives-panel.png"
# The panel re-reads the board every 0.25 s; generous for two shared cores.
LIVE_MS = 3000


async def test_an_operator_sees_the_drives_in_words_and_asks_to_enable(
    running_console: RunningConsole,
    services: Services,
    drive_board: Feed[DriveBoard],
    page: Page,
) -> None:
    errors = collect_errors(page)
    await log_in(page, running_console.base_url, "op1")
    panel = page.locator("#drives")
    conveyor = page.locator('li.drive[data-drive="conveyor"]')
    gripper = page.locator('li.drive[data-drive="gripper"]')

    # Nothing heard from the gateway yet: said plainly, nothing may be asked.
    await expect(page.locator("#drives-board")).to_have_text(
        "Drive state unknown: nothing heard from gateways.canopen yet"
    )
    await expect(conveyor.locator(".drive-condition")).to_have_text("Drive state unknown")
    await expect(conveyor.locator('button[data-action="enable"]')).to_be_disabled()
    await expect(page.locator("#drives-note")).to_contain_text(
        "This console is not a safety function"
    )

    await services.clock.advance(1.0)
    await drive_board.publish(both_switch_on_disabled(services.clock.monotonic_ns()))

    await expect(panel).to_have_attribute("data-live", "true", timeout=LIVE_MS)
    await expect(page.locator("#drives-board")).to_have_text("CANopen bus up")
    for card, node in ((conveyor, 2), (gripper, 3)):
        await expect(card.locator(".drive-name")).to_have_text(
            f"{await card.get_attribute('data-drive')} (node {node})"
        )
        await expect(card.locator('dd[data-fact="nmt"]')).to_have_text("Operational")
        await expect(card.locator('dd[data-fact="state"]')).to_have_text("Switch on disabled")
        await expect(card.locator('dd[data-fact="heartbeat"]')).to_have_text("40 ms ago")
        await expect(card.locator('dd[data-fact="emcy"]')).to_have_text("none")
        await expect(card.locator(".drive-condition")).to_have_text("Disabled")
        await expect(card).to_have_attribute("data-abnormal", "false")
    await expect(conveyor.locator('button[data-action="enable"]')).to_be_enabled()
    await expect(conveyor.locator('button[data-action="disable"]')).to_be_disabled()
    await expect(conveyor.locator('button[data-action="fault_reset"]')).to_be_disabled()

    # A gloved finger: the buttons are big.
    box = await conveyor.locator('button[data-action="enable"]').bounding_box()
    assert box is not None and box["height"] >= 48 and box["width"] >= 120, box

    await conveyor.locator('button[data-action="enable"]').click()
    await expect(conveyor.locator(".drive-result")).to_have_text(
        "Enable asked (approval A-drive): waiting for a second person's approval on the "
        "approvals page."
    )
    [call] = services.jobs.called("request_drive_action")
    assert (call.args[0].person, call.args[1], call.args[2]) == (
        "op1",
        DriveAction.ENABLE,
        "conveyor",
    )

    await drive_board.publish(gripper_faulted(services.clock.monotonic_ns()))

    await expect(gripper.locator(".drive-condition")).to_have_text("Fault", timeout=LIVE_MS)
    await expect(gripper).to_have_attribute("data-abnormal", "true")
    await expect(gripper.locator('dd[data-fact="state"]')).to_have_text("Fault")
    await expect(gripper.locator('dd[data-fact="emcy"]')).to_contain_text(
        "Continuous over-current, code 0x2310, at 2026-12-18"
    )
    await expect(gripper.locator(".drive-problem")).to_have_text(
        "drive gripper in fault (Continuous over-current, EMCY 0x2310)"
    )
    await expect(gripper.locator('button[data-action="fault_reset"]')).to_be_enabled()
    await expect(gripper.locator('button[data-action="enable"]')).to_be_disabled()
    await page.screenshot(path=SCREENSHOT, full_page=True)

    # The gateway stops standing behind its board: past the data-age limit it is unknown.
    await services.clock.advance(0.6)

    await expect(panel).to_have_attribute("data-live", "false", timeout=LIVE_MS)
    await expect(page.locator("#drives-board")).to_have_text(
        "Drive state unknown: no current drive state from the CANopen gateway"
    )
    for card in (conveyor, gripper):
        await expect(card.locator(".drive-condition")).to_have_text("Drive state unknown")
        await expect(card.locator('dd[data-fact="state"]')).to_have_text("Unknown")
        await expect(card.locator("button")).to_have_count(3)
        for button in await card.locator("button").all():
            await expect(button).to_be_disabled()
    assert errors == []


async def test_a_viewer_sees_the_drives_without_buttons(
    running_console: RunningConsole,
    services: Services,
    drive_board: Feed[DriveBoard],
    page: Page,
) -> None:
    errors = collect_errors(page)
    await services.clock.advance(1.0)
    await drive_board.publish(both_switch_on_disabled(services.clock.monotonic_ns()))
    await log_in(page, running_console.base_url, "viewer")

    conveyor = page.locator('li.drive[data-drive="conveyor"]')
    await expect(conveyor.locator('dd[data-fact="state"]')).to_have_text("Switch on disabled")
    await expect(page.locator("#drive-cards button")).to_have_count(0)
    await expect(page.locator("#drives-note")).to_contain_text(
        "Drive requests are made by operators"
    )
    assert errors == []
