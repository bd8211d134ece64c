"""The alarms page and the alarm horn.

On a real `cell run --sim` in Debian's Chromium: an injected guard-door fault shows in the list
with its priority in words and shape and sounds the horn; op1 silences it (the horn goes quiet)
and acknowledges it through the confirmation dialogs; a reset is refused in words next to the
list; the journal search shows the acknowledgement with op1's name, and the KPIs draw bars. A
viewer sees the list without buttons, and the viewer's own session is refused a POST by hand.
No console errors (CSP violations are errors) apart from the refused call's own.

On the in-memory console with a fake alarm service, with sound held back until a gesture (as a
console's ordinary browser does): the horn asks for a tap, sounds after it, goes quiet when the
alarm is silenced, stays quiet for a shelved or out-of-service alarm, and can be switched off.
"""

from __future__ import annotations

import re

import httpx
import pytest
from playwright.async_api import Browser, Page, expect

from alarms._engine import EngineSettings
from cell._alarmtypes import AlarmInfo, AlarmPriority, AlarmState
from tests.conftest import VIEWPORT, RunningCell
from tests.web.browser_support import collect_errors
from tests.web.web_support import LoggedIn, RunningConsole, Services
from web._lists import ALARMS_PERIOD_S
from web._pages_alarms import SHELVE_CHOICES_S

pytestmark = pytest.mark.timeout(90)

DOOR = "safety.guard_door_open"


async def _log_in(page: Page, base_url: str, username: str, password: str) -> None:
    await page.goto(base_url + "/alarms")
    await expect(page).to_have_url(base_url + "/login")
    await page.locator("#username").fill(username)
    await page.locator("#password").fill(password)
    await page.locator("#login-submit").click()
    await expect(page).to_have_url(base_url + "/")
    await page.locator("#nav-alarms").click()
    await expect(page).to_have_url(base_url + "/alarms")
    await expect(page.locator("body")).to_have_attribute("data-connection", "live")


def _acknowledge_what_is_there(cell: RunningCell) -> None:
    # Start-up may leave alarms waiting (the link coming up); the test starts from a quiet horn.
    op = cell.client("op1", "op1-sim")
    try:
        for alarm in op.get("/api/alarms").json():
            if alarm["state"] in ("unack_active", "returned_unack"):
                assert op.post(f"/api/alarms/{alarm['key']}/ack", json={}).status_code == 200
    finally:
        op.close()


async def _confirm(page: Page, row_button: str, effect: str) -> None:
    await page.locator(f'tr[data-alarm-key="{DOOR}"] button[data-action="{row_button}"]').click()
    await expect(page.locator("#action-effect")).to_contain_text(effect)
    await page.locator("#action-confirm").click()
    await expect(page.locator("#action-dialog")).to_be_hidden()


async def test_a_fault_sounds_the_horn_and_is_silenced_acknowledged_and_journaled(
    running_cell: RunningCell, browser: Browser, page: Page
) -> None:
    base_url = running_cell.base_url
    errors = collect_errors(page)
    _acknowledge_what_is_there(running_cell)
    await _log_in(page, base_url, "op1", "op1-sim")
    horn = page.locator("#horn-toggle")
    await expect(horn).to_have_attribute("data-horn", "quiet")

    assert running_cell.mockplc("inject", "guard-open").returncode == 0
    row = page.locator(f'tr[data-alarm-key="{DOOR}"]')
    await expect(row.locator(".priority-text")).to_have_text("2 High", timeout=10_000)
    await expect(row.locator(".priority-shape")).to_have_class(re.compile(r"\bshape-triangle\b"))
    await expect(row.locator(".alarm-state")).to_have_text("unacknowledged")
    await expect(row.locator(".alarm-markers")).to_contain_text("Latched: needs a reset")
    await expect(row.locator(".alarm-action")).to_contain_text("Close the guard door.")
    await expect(horn).to_have_attribute("data-horn", "sounding")
    await expect(horn).to_have_attribute("data-audio", "allowed")
    await expect(horn).to_have_text("Horn: sounding")

    # The open door trips more than one alarm; the horn goes quiet once each is silenced, and
    # a silenced alarm still waits for an acknowledgement.
    await _confirm(page, "silence", "The horn stops for “Guard door open”.")
    await expect(row.locator(".alarm-markers")).to_contain_text("Silenced")
    silence = page.locator('#alarm-rows button[data-action="silence"]')
    for left in reversed(range(await silence.count())):
        await expect(horn).to_have_attribute("data-horn", "sounding")
        await silence.first.click()
        await page.locator("#action-confirm").click()
        await expect(silence).to_have_count(left)
    await expect(horn).to_have_attribute("data-horn", "quiet")
    await expect(horn).to_have_text("Horn: quiet")
    await expect(row.locator(".alarm-state")).to_have_text("unacknowledged")

    await _confirm(page, "ack", "acknowledged under your name (op1)")
    await expect(row.locator(".alarm-state")).to_have_text("acknowledged")
    await expect(page.locator("#action-result")).to_contain_text("Acknowledged by you")

    # Reset says what it does (and does not) do; refused now, in words next to the list.
    await page.locator(f'tr[data-alarm-key="{DOOR}"] button[data-action="reset"]').click()
    await expect(page.locator("#action-effect")).to_contain_text(
        "The alarm clears; the cell still needs the safety reset at the PLC and an approval "
        "before it moves."
    )
    await page.locator("#action-confirm").click()
    await expect(page.locator("#action-refusal")).to_contain_text(
        "Reset “Guard door open” refused:"
    )
    await expect(row).to_have_count(1)

    # The journal has the acknowledgement with the person; the CSV link carries the filter.
    await page.locator("#journal-key").fill(DOOR)
    await page.locator("#journal-submit").click()
    ack = page.locator('#journal-rows tr[data-event="ack"]')
    await expect(ack.locator(".journal-person")).to_have_text("op1")
    await expect(ack.locator(".journal-event")).to_have_text("Acknowledged")
    csv_link = page.locator("#journal-csv")
    await expect(csv_link).to_have_attribute("href", re.compile(r"key=safety\.guard_door_open"))
    exported = await page.request.get(base_url + str(await csv_link.get_attribute("href")))
    assert exported.ok and ",ack," in await exported.text() and ",op1," in await exported.text()

    # The KPIs count the activation.
    await expect(page.locator("#kpi-rate rect.bar").first).to_be_visible(timeout=10_000)
    await expect(page.locator('#kpi-priority rect.bar[data-key="high"]')).to_be_visible()
    await expect(page.locator(f'#kpi-top rect.bar[data-key="{DOOR}"]')).to_be_visible()
    await page.screenshot(path="/tmp/alarms.png", full_page=True)

    # A viewer sees the list but no buttons; their session may not act by hand either.
    context = await browser.new_context(viewport=VIEWPORT)
    try:
        viewer_page = await context.new_page()
        viewer_errors = collect_errors(viewer_page)
        await _log_in(viewer_page, base_url, "viewer", "viewer-sim")
        viewer_row = viewer_page.locator(f'tr[data-alarm-key="{DOOR}"]')
        await expect(viewer_row.locator(".alarm-state")).to_have_text("acknowledged")
        await expect(viewer_page.locator("#alarm-rows button")).to_have_count(0)
        session = await context.request.get(base_url + "/api/session")
        token = (await session.json())["csrf_token"]
        refused = await context.request.post(
            f"{base_url}/api/alarms/{DOOR}/ack", data={}, headers={"X-CSRF-Token": token}
        )
        assert refused.status == 403
        # The horn switch is per browser and survives a reload.
        await viewer_page.locator("#horn-toggle").click()
        await expect(viewer_page.locator("#horn-toggle")).to_have_attribute("data-horn", "off")
        await viewer_page.reload()
        await expect(viewer_page.locator("#horn-toggle")).to_have_attribute("data-horn", "off")
        await expect(viewer_page.locator("#horn-toggle")).to_have_text("Horn: off")
        assert viewer_errors == []
    finally:
        await context.close()
    # The refused reset is logged by the browser itself (a 409 resource); nothing else may be.
    assert [e for e in errors if "409" not in e] == []


async def test_a_viewer_gets_the_page_without_the_actions(viewer: LoggedIn) -> None:
    page = (await viewer.get("/alarms")).text
    assert 'data-can-operate="false"' in page
    assert '<th scope="col">Actions</th>' not in page
    assert 'id="nav-alarms" href="/alarms" aria-current="page"' in page


async def test_a_supervisor_gets_the_actions_and_may_shelve(supervisor: LoggedIn) -> None:
    page = (await supervisor.get("/alarms")).text
    assert 'data-can-supervise="true"' in page
    assert '<th scope="col">Actions</th>' in page
    assert 'id="shelve-duration"' in page


async def test_the_shelve_choices_end_at_the_alarm_services_limit() -> None:
    longest = max(seconds for seconds, _text in SHELVE_CHOICES_S)
    assert longest == EngineSettings().shelve_max_s
    assert SHELVE_CHOICES_S[0][0] == 0, "one-shot first"


async def test_without_a_session_the_page_sends_you_to_log_in(client: httpx.AsyncClient) -> None:
    response = await client.get("/alarms")
    assert response.status_code == 303
    assert response.headers["location"] == "/login"


def _estop(key: str = "safety.estop", **overlays: bool) -> AlarmInfo:
    return AlarmInfo(
        key=key,
        text="Emergency stop pressed",
        priority=AlarmPriority.CRITICAL,
        state=AlarmState.UNACK_ACTIVE,
        latched=True,
        shelved=overlays.get("shelved", False),
        suppressed=False,
        out_of_service=overlays.get("out_of_service", False),
        first_out=True,
        chattering=False,
        silenced=overlays.get("silenced", False),
        since_ns=1_700_000_000_000_000_000,
        action="Find out why the e-stop was pressed.",
    )


# Chromium under Playwright lets Web Audio play at once (Playwright's own calls count as user
# gestures, whatever --autoplay-policy says); this holds sound back until the page is touched, as
# a console's ordinary browser does: a resume is allowed only within a second of a real click.
HOLD_SOUND_UNTIL_A_GESTURE = """
(() => {
  let touchedAt = -Infinity;
  for (const name of ["pointerdown", "keydown", "click"]) {
    window.addEventListener(name, (event) => {
      if (event.isTrusted) {
        touchedAt = performance.now();
      }
    }, { capture: true });
  }
  const Browser = window.AudioContext;
  window.AudioContext = class extends Browser {
    constructor(...options) {
      super(...options);
      this.allowed = false;
      // The context starts running by itself a moment after it is made; hold it back then too.
      this.addEventListener("statechange", () => {
        if (!this.allowed && this.state === "running") {
          this.suspend();
        }
      });
      this.suspend();
    }
    resume() {
      if (performance.now() - touchedAt > 1000) {
        return Promise.reject(new DOMException("needs a gesture", "NotAllowedError"));
      }
      this.allowed = true;
      return super.resume();
    }
  };
})();
"""


async def test_the_horn_asks_for_a_tap_then_sounds_until_silenced(
    running_console: RunningConsole, services: Services, page: Page
) -> None:
    async def publish(*alarms: AlarmInfo) -> None:
        services.alarms.alarms = list(alarms)
        await services.clock.advance(ALARMS_PERIOD_S)  # the console's list watcher reads it

    errors = collect_errors(page)
    await page.add_init_script(HOLD_SOUND_UNTIL_A_GESTURE)
    base_url = running_console.base_url
    # Logged in without a click, so nobody has touched a page of the console yet.
    login = {"username": "op1", "password": "op1-sim"}
    assert (await page.context.request.post(base_url + "/api/session", data=login)).ok
    await page.goto(base_url + "/alarms")
    await expect(page.locator("body")).to_have_attribute("data-connection", "live")
    horn = page.locator("#horn-toggle")

    await publish(_estop())
    await expect(horn).to_have_attribute("data-horn", "sounding")
    await expect(horn).to_have_attribute("data-audio", "blocked")
    await expect(horn).to_contain_text("Tap to enable sound")
    await horn.click()
    await expect(horn).to_have_attribute("data-audio", "allowed")
    await expect(horn).to_have_text("Horn: sounding")
    await expect(horn).to_have_attribute("aria-pressed", "true")

    await publish(_estop(silenced=True))
    await expect(horn).to_have_attribute("data-horn", "quiet")

    shelved = _estop("safety.shelved_one", shelved=True)
    removed = _estop("safety.out_of_service_one", out_of_service=True)
    await publish(_estop(silenced=True), shelved, removed)
    await expect(page.locator('tr[data-alarm-key="safety.shelved_one"]')).to_have_count(1)
    await expect(horn).to_have_attribute("data-horn", "quiet")

    await publish(_estop("safety.again"))
    await expect(horn).to_have_attribute("data-horn", "sounding")
    await horn.click()
    await expect(horn).to_have_attribute("data-horn", "off")
    await expect(horn).to_have_attribute("aria-pressed", "false")
    assert errors == []
