"""The console's cell Stop (`POST /api/cell/stop` and the button on every page).

Over HTTP with the fakes: any operator stops the cell in their own name without the control seat,
a viewer or a forged call sends nothing, the jobs service is told only after the stop went out
and never holds the answer up beyond its bound, and a gateway that is down or stuck says so.

In Debian's Chromium against the fakes: the button is on every page at 1280x800 and 800x1280,
big, beside the banner and in view at every scroll position; F9 presses it, but not while typing.

In Chromium against a real `cell run --sim` (the must-hold): with a job running and the jobs
service frozen (SIGSTOP), an operator on the Jobs page at 800x1280 presses Stop and the mock PLC
executes the stop within 1 s of the press; a viewer's page has no Stop and the route refuses them.
"""

from __future__ import annotations

import asyncio
import signal
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from playwright.async_api import Browser, Page, Response, ViewportSize, expect

from cell._jobtypes import JobState, JobSubstate
from cell._types import Actor, AuditEntryDraft, CommandOutcome, CommandResult
from tests.cell_flow import (
    IDLE,
    ROBOT_MODE,
    RUNNING,
    Operators,
    executed_since,
    job_of,
    job_where,
    journal_index,
    ledger,
    mock_of,
    signal_service,
)
from tests.conftest import RunningCell, wait_for
from tests.web.browser_support import collect_errors
from tests.web.browser_support import log_in as log_in_page
from tests.web.web_support import (
    FakeJobOrders,
    FakeStop,
    LoggedIn,
    RunningConsole,
    Services,
    job_status,
    log_in,
)
from web._auth import session_tag
from web._cellstop import DEFAULT_REASON, JOBS_TOLD_WAIT_S, STOP_ANSWER_S
from web._console import console_of

STOP = "/api/cell/stop"
Login = Callable[[str], Awaitable[LoggedIn]]


@pytest.fixture
async def login(app: FastAPI) -> AsyncIterator[Login]:
    """Log a user in with a client of their own (one browser each)."""
    clients: list[httpx.AsyncClient] = []

    async def log_in_as(user: str) -> LoggedIn:
        client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://c")
        clients.append(client)
        return await log_in(client, user)

    yield log_in_as
    for client in clients:
        await client.aclose()
    await console_of(app).late_calls.aclose()


@pytest.fixture(autouse=True)
def _a_job_running(services: Services) -> None:
    services.jobs.put(job_status("J1", JobState.RUNNING))


async def _reached(fake: FakeStop | FakeJobOrders, method: str) -> None:
    """Wait until the request in flight has called `method` of a fake (FastAPI runs the sync
    dependencies in a worker thread, so yielding to the loop alone does not get it there)."""
    async with asyncio.timeout(5):
        await fake.reached(method)


async def _settle() -> None:
    # Let the loop run what is ready; no clock is read or moved.
    for _ in range(20):
        await asyncio.sleep(0)


async def _answered(answer: asyncio.Future[httpx.Response]) -> httpx.Response:
    async with asyncio.timeout(5):
        return await answer


def _terminal(user: LoggedIn) -> str:
    # As every other route names the console a person sits at: address and session tag.
    return f"127.0.0.1#{session_tag(user.client.cookies['cell_session'])}"


# --- Over HTTP, with the console's fakes ------------------------------------------------------


async def test_an_operator_without_the_seat_stops_the_cell_in_their_own_name(
    login: Login, services: Services
) -> None:
    holder = await (await login("op2")).take_seat()
    op1 = await login("op1")

    response = await op1.post(STOP)

    assert response.status_code == 200, response.text
    assert response.json() == {
        "accepted": True,
        "outcome": "accepted",
        "detail": "The robot stopped.",
        "jobs_told": True,
        "jobs_detail": "job J1 is Interrupted (Suspended)",
    }
    assert services.stop.actors == [Actor(service="web", person="op1", terminal=_terminal(op1))]
    assert services.stop.called("stop")[0].args[1] == DEFAULT_REASON
    # The job says who stopped the cell; the seat stayed where it was.
    job = services.jobs.jobs["J1"]
    assert (job.state, job.substate) == (JobState.INTERRUPTED, JobSubstate.SUSPENDED)
    assert job.history[-1].actor.person == "op1"
    assert job.history[-1].reason == f"the cell was stopped by op1 via web: {DEFAULT_REASON}"
    assert (await holder.get("/api/seat")).json()["you_hold"] is True


@pytest.mark.parametrize("user", ["sup1", "admin"])
async def test_supervisors_and_admins_may_stop_too(
    login: Login, services: Services, user: str
) -> None:
    response = await (await login(user)).post(STOP, json={"reason": "checking the gripper"})

    assert response.status_code == 200, response.text
    assert response.json()["accepted"] is True
    assert [call.args[1] for call in services.stop.called("stop")] == ["checking the gripper"]
    assert services.stop.actors[0].person == user


async def test_a_viewer_is_refused_nothing_is_sent_and_the_refusal_is_ledgered(
    login: Login, services: Services, recorded: list[AuditEntryDraft]
) -> None:
    viewer = await login("viewer")

    response = await viewer.post(STOP)

    assert response.status_code == 403
    assert response.json() == {
        "error": "your roles (viewer) may not do this; it needs admin or operator or supervisor"
    }
    assert services.stop.calls == []
    assert services.jobs.called("cell_stopped") == []
    assert services.jobs.jobs["J1"].state is JobState.RUNNING
    denied = [entry for entry in recorded if entry.action == "web.denied"]
    assert [(entry.person, entry.parameters["route"]) for entry in denied] == [("viewer", STOP)]


async def test_a_call_without_the_csrf_token_sends_nothing(
    login: Login, services: Services
) -> None:
    op1 = await login("op1")
    other = await login("op2")

    for headers in ({}, {"X-CSRF-Token": ""}, {"X-CSRF-Token": other.csrf}):
        response = await op1.client.post(STOP, headers=headers)
        assert response.status_code == 403, headers
        assert "X-CSRF-Token" in response.json()["error"]
    assert services.stop.calls == []
    assert services.jobs.called("cell_stopped") == []


async def test_the_jobs_service_is_told_only_after_the_stop_went_out(
    login: Login, services: Services
) -> None:
    op1 = await login("op1")
    services.stop.gate = asyncio.Event()  # the gateway has the stop and has not answered yet

    answer = asyncio.ensure_future(op1.post(STOP))
    await _reached(services.stop, "stop")
    await _settle()
    assert services.jobs.called("cell_stopped") == []
    assert not answer.done()

    services.stop.gate.set()
    response = await answer

    assert response.status_code == 200
    [told] = services.jobs.called("cell_stopped")
    assert told.args == (services.stop.actors[0], DEFAULT_REASON)


async def test_a_jobs_service_that_never_answers_holds_the_answer_up_only_for_its_bound(
    login: Login, services: Services
) -> None:
    op1 = await login("op1")
    frozen = services.jobs.cell_stopped_gate = asyncio.Event()  # SIGSTOPped

    answer = asyncio.ensure_future(op1.post(STOP))
    await _reached(services.jobs, "cell_stopped")
    assert len(services.stop.calls) == 1, "the stop goes out first"
    await services.clock.advance(JOBS_TOLD_WAIT_S - 0.001)
    assert not answer.done()
    # The bound passes on the console's clock: the answer comes without the jobs service.
    await services.clock.advance(0.001)
    response = await _answered(answer)

    assert response.status_code == 200
    assert response.json() == {
        "accepted": True,
        "outcome": "accepted",
        "detail": "The robot stopped.",
        "jobs_told": False,
        "jobs_detail": "no answer within 1 s; it is told when it answers",
    }
    # The call was not withdrawn: once the jobs service runs again, the job says who stopped it.
    assert services.jobs.jobs["J1"].state is JobState.RUNNING
    frozen.set()
    await _settle()
    job = services.jobs.jobs["J1"]
    assert (job.state, job.history[-1].actor.person) == (JobState.INTERRUPTED, "op1")


async def test_a_jobs_service_that_is_down_does_not_fail_the_stop(
    login: Login, services: Services
) -> None:
    op1 = await login("op1")
    services.jobs.down = True

    response = await op1.post(STOP)

    assert response.status_code == 200
    body = response.json()
    assert (body["accepted"], body["jobs_told"]) == (True, False)
    assert body["jobs_detail"].startswith("unavailable (")
    assert len(services.stop.calls) == 1


async def test_a_gateway_that_cannot_be_reached_is_a_503_naming_it(
    login: Login, services: Services
) -> None:
    op1 = await login("op1")
    services.stop.down = True

    response = await op1.post(STOP)

    assert response.status_code == 503
    assert response.json() == {"error": "the PLC gateway service is unavailable, try again"}
    # Nothing was stopped, so the job is not told it was.
    assert services.jobs.called("cell_stopped") == []


async def test_a_gateway_that_does_not_answer_is_a_504_within_its_bound(
    login: Login, services: Services
) -> None:
    op1 = await login("op1")
    stuck = services.stop.gate = asyncio.Event()

    answer = asyncio.ensure_future(op1.post(STOP))
    await _reached(services.stop, "stop")
    await services.clock.advance(STOP_ANSWER_S - 0.001)
    assert not answer.done()
    await services.clock.advance(0.001)
    response = await _answered(answer)

    assert response.status_code == 504
    assert response.json()["error"].startswith(
        "the PLC gateway did not answer the stop within 5 s; it may still carry it out"
    )
    assert services.jobs.called("cell_stopped") == []
    stuck.set()


async def test_a_stop_the_plc_did_not_carry_out_says_so_and_the_job_still_hears_of_it(
    login: Login, services: Services
) -> None:
    op1 = await login("op1")
    services.stop.result = CommandResult(
        CommandOutcome.LINK_DOWN, "The PLC link is down; the stop could not be written."
    )

    response = await op1.post(STOP, json={"reason": "  smoke at station 2  "})

    assert response.status_code == 200
    body = response.json()
    assert (body["accepted"], body["outcome"]) == (False, "link_down")
    assert body["detail"] == "The PLC link is down; the stop could not be written."
    # The job stops asking for cycles, which only withholds motion; its history says why.
    [told] = services.jobs.called("cell_stopped")
    assert told.args[1] == "smoke at station 2 (the PLC gateway answered link_down)"
    assert body["jobs_told"] is True


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({"reason": "x" * 201}, "reason: String should have at most 200 characters"),
        ({"reason": "first line\nsecond line"}, "reason: reason may not contain control"),
        ({"reason": 5}, "reason: Input should be a valid string"),
        (["reason"], "the body is not valid"),
    ],
)
async def test_a_malformed_reason_is_a_422_and_sends_nothing(
    login: Login, services: Services, body: object, message: str
) -> None:
    op1 = await login("op1")

    response = await op1.post(STOP, json=body)

    assert response.status_code == 422
    assert response.json()["error"].startswith(message), response.text
    assert services.stop.calls == []


async def test_the_schema_documents_the_route_for_integrators(client: httpx.AsyncClient) -> None:
    schema = (await client.get("/openapi.json")).json()
    operation = schema["paths"][STOP]["post"]

    assert operation["x-roles"] == ["admin", "operator", "supervisor"]
    assert operation["security"] == [{"session": [], "csrf": []}]
    assert {"200", "401", "403", "422", "503", "504"} <= set(operation["responses"])
    answer = schema["components"]["schemas"]["CellStopOut"]
    assert set(answer["required"]) == {"accepted", "outcome", "detail", "jobs_told", "jobs_detail"}
    assert schema["components"]["schemas"]["CellStopIn"]["properties"]["reason"]["maxLength"] == 200


# --- In Chromium, against the fakes -----------------------------------------------------------

SIZES = [ViewportSize(width=1280, height=800), ViewportSize(width=800, height=1280)]
PAGES = ["/", "/approvals", "/jobs", "/alarms", "/audit"]
# Enough jobs that the Jobs page scrolls at both sizes.
JOBS_ON_THE_LIST = 40

# Run in the page: the Stop button's box, whether it is what a finger at its centre touches,
# and which of the banner's words, the notice or the page links it covers.
_STOP_BOX = """() => {
  const button = document.getElementById("cell-stop");
  const box = button.getBoundingClientRect();
  const hit = document.elementFromPoint(box.left + box.width / 2, box.top + box.height / 2);
  const others = ["#banner-state", "#banner-reasons", "#not-safety-notice", "nav.pages a"]
    .flatMap((selector) => [...document.querySelectorAll(selector)]);
  const covers = others.filter((other) => {
    const o = other.getBoundingClientRect();
    return o.width > 0 && Math.min(box.right, o.right) - Math.max(box.left, o.left) > 0 &&
      Math.min(box.bottom, o.bottom) - Math.max(box.top, o.top) > 0;
  }).map((other) => other.id || other.textContent.trim());
  return {
    top: box.top, bottom: box.bottom, left: box.left, right: box.right, height: box.height,
    width: document.documentElement.clientWidth, view: document.documentElement.clientHeight,
    touched: hit !== null && button.contains(hit), covers, scrolled: window.scrollY,
  };
}"""


def _in_view(box: dict[str, Any], where: str) -> None:
    assert box["height"] >= 56, (where, box)
    assert box["top"] >= 0 and box["bottom"] <= box["view"], (where, box)
    assert box["left"] >= 0 and box["right"] <= box["width"], (where, box)
    assert box["touched"], (where, "something covers the Stop button", box)


async def test_the_stop_is_on_every_page_big_and_in_view_at_every_scroll_position(
    running_console: RunningConsole, services: Services, browser: Browser
) -> None:
    for n in range(JOBS_ON_THE_LIST):
        services.jobs.put(job_status(f"LIST-{n:02}", JobState.ENDED, runs_completed=10))
    await services.clock.advance(1.0)  # the console's next look at the job list
    for size in SIZES:
        context = await browser.new_context(viewport=size)
        try:
            page = await context.new_page()
            errors = collect_errors(page)
            await log_in_page(page, running_console.base_url, "op1")
            scrolled = 0
            for path in PAGES:
                where = f"{path} at {size['width']}x{size['height']}"
                await page.goto(running_console.base_url + path)
                await expect(page.locator("body")).to_have_attribute("data-connection", "live")
                if path == "/jobs":
                    await expect(page.locator("#job-rows tr")).to_have_count(JOBS_ON_THE_LIST + 1)
                stop = page.locator("#cell-stop")
                await expect(stop).to_have_accessible_name("Stop cell")
                await expect(stop.locator("kbd")).to_have_text("F9")
                await expect(stop).to_have_attribute("aria-keyshortcuts", "F9")
                assert "(F9)" in (await stop.get_attribute("title") or "")
                at_top = await page.evaluate(_STOP_BOX)
                _in_view(at_top, where)
                assert at_top["covers"] == [], (where, at_top)
                await page.evaluate("window.scrollTo(0, document.documentElement.scrollHeight)")
                at_bottom = await page.evaluate(_STOP_BOX)
                _in_view(at_bottom, f"{where}, scrolled to the end")
                scrolled = max(scrolled, at_bottom["scrolled"])
            # The Jobs page, at least, is longer than the window: the check above means something.
            assert scrolled > 200, size
            assert errors == []
        finally:
            await context.close()
    assert services.stop.calls == []


async def test_f9_presses_stop_on_any_page_but_not_while_typing_in_a_field(
    running_console: RunningConsole, services: Services, page: Page
) -> None:
    errors = collect_errors(page)
    await page.set_viewport_size(SIZES[1])
    await log_in_page(page, running_console.base_url, "op1")
    await page.goto(running_console.base_url + "/jobs")
    await expect(page.locator("body")).to_have_attribute("data-connection", "live")
    button, label = page.locator("#cell-stop"), page.locator("#cell-stop-text")
    result = page.locator("#cell-stop-result")
    services.stop.gate = asyncio.Event()  # the gateway takes a moment to answer

    await page.keyboard.press("F9")

    await expect(label).to_have_text("Stopping…")
    await expect(result).to_have_text("Stopping the cell…")
    services.stop.gate.set()
    await expect(label).to_have_text("Stopped")
    await expect(result).to_contain_text("The robot stopped. Jobs service: job J1 is Interrupted")
    assert [actor.person for actor in services.stop.actors] == ["op1"]

    # In a field one types in, F9 is the field's: nothing is pressed. (Were it, the held-up
    # answer would keep the button at "Stopping…", and the gateway would count three stops.)
    services.stop.gate = asyncio.Event()
    await page.locator("#filter-text").focus()
    await page.keyboard.press("F9")
    assert await button.get_attribute("data-state") == "stopped"
    await page.locator("#filter-text").blur()
    services.stop.gate.set()
    await page.keyboard.press("F9")
    await expect(result).to_contain_text("no job was running")
    assert len(services.stop.calls) == 2
    assert errors == []


# --- In Chromium, against a real `cell run --sim`: the must-hold -------------------------------

PORTRAIT = ViewportSize(width=800, height=1280)
# "Within 1 s of the press", from just before the click to the scan of the mock PLC that
# executed the STOP (both CLOCK_MONOTONIC on this host).
PRESS_TO_STOP_NS = 1_000_000_000
# Program 5 runs 5 s cycles: a job of this many runs is still running when the test stops it.
LONG_RUNS = 50


def _first_stop_since(cell: RunningCell, index: int) -> dict[str, Any] | None:
    stops = [e for e in executed_since(mock_of(cell), index) if e["command_name"] == "STOP"]
    return stops[0] if stops else None


def _stop_ledgered(cell: RunningCell, cmd_seq: int) -> Any:
    """The gateway's outcome entry of the stop the mock executed, or None yet (the gateway
    records the write alongside it first, as `sending`, then its outcome)."""
    for record in ledger(cell):
        if (
            record.action == "cell.command.stop"
            and record.parameters.get("cmd_seq") == cmd_seq
            and record.result != "sending"
        ):
            return record
    return None


async def _press_and_measure(cell: RunningCell, press: Callable[[], Awaitable[None]]) -> int:
    """Press Stop (`press`) with the robot running; the ns from the press to the STOP the mock
    executed, once the robot is idle again; the STOP is the console's, by op1."""
    mock = mock_of(cell)
    assert mock.registers(ROBOT_MODE, 1)[0] == RUNNING
    before = journal_index(mock)
    pressed_ns = time.monotonic_ns()
    await press()
    stop = wait_for(lambda: _first_stop_since(cell, before), 5, what="a STOP on the mock")
    press_to_stop_ns = int(stop["monotonic_ns"]) - pressed_ns
    print(f"press to STOP executed by the mock PLC: {press_to_stop_ns / 1e6:.1f} ms")
    wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == IDLE, 5, what="the robot idle")
    record = wait_for(lambda: _stop_ledgered(cell, stop["seq"]), 5, what="the stop in the ledger")
    assert (record.person, record.result) == ("op1", "accepted")
    assert record.parameters["source_service"] == "web"
    return press_to_stop_ns


async def _viewer_cannot_stop(cell: RunningCell, browser: Browser) -> None:
    """At the operator's size a viewer's Jobs page has no Stop, F9 sends nothing, and the route
    refuses the viewer's own CSRF token from the browser's console; the robot runs on."""
    context = await browser.new_context(viewport=PORTRAIT)
    try:
        page = await context.new_page()
        await log_in_page(page, cell.base_url, "viewer")
        await page.goto(cell.base_url + "/jobs")
        await expect(page.locator("body")).to_have_attribute("data-connection", "live")
        await expect(page.locator("#cell-bar #safety-banner")).to_be_visible()
        await expect(page.locator("#cell-stop")).to_have_count(0)
        sent: list[str] = []
        page.on("request", lambda request: sent.append(request.url))
        await page.keyboard.press("F9")
        status: int = await page.evaluate(
            """async () => {
                const session = await (await fetch("/api/session")).json();
                const response = await fetch("/api/cell/stop", {method: "POST",
                    headers: {"X-CSRF-Token": session.csrf_token}});
                return response.status;
            }"""
        )
        assert status == 403
        assert [url for url in sent if url.endswith(STOP)] == [cell.base_url + STOP]
    finally:
        await context.close()
    assert mock_of(cell).registers(ROBOT_MODE, 1)[0] == RUNNING
    denied = [r for r in ledger(cell) if r.action == "web.denied" and r.person == "viewer"]
    assert [r.parameters["route"] for r in denied] == [STOP]


@pytest.mark.timeout(180)
async def test_an_operator_stops_the_cell_within_a_second_while_the_jobs_service_is_frozen(
    running_cell: RunningCell, browser: Browser
) -> None:
    cell = running_cell
    wait_for(lambda: cell.status()["safety"]["ok"], 15, what="a safe cell")
    context = await browser.new_context(viewport=PORTRAIT)
    with Operators.of(cell) as operators:
        try:
            page = await context.new_page()
            errors = collect_errors(page)
            failed: list[str] = []

            def note_failure(response: Response) -> None:
                if response.status >= 500:
                    failed.append(f"{response.status} {response.request.method} {response.url}")

            page.on("response", note_failure)
            await log_in_page(page, cell.base_url, "op1")
            await page.goto(cell.base_url + "/jobs")
            await expect(page.locator("body")).to_have_attribute("data-connection", "live")
            stop, label = page.locator("#cell-stop"), page.locator("#cell-stop-text")
            result = page.locator("#cell-stop-result")
            await expect(stop).to_be_visible()

            operators.run_job(cell, "STOP-1", program=5, runs=LONG_RUNS)
            await _viewer_cannot_stop(cell, browser)

            # The jobs service hangs: a job's own Stop would go nowhere; the cell's Stop does not
            # go through it. Pressed at once, long before the frozen holder's lease runs out (3 s).
            signal_service(cell, "jobs", signal.SIGSTOP)
            try:

                async def click() -> None:
                    await stop.click()
                    await expect(label).to_have_text("Stopping…")

                clicked_ns = await _press_and_measure(cell, click)
                await expect(label).to_have_text("Stopped", timeout=5_000)
                await expect(result).to_contain_text("The robot stopped.")
                await expect(result).to_contain_text("The jobs service was not told: no answer")
            finally:
                signal_service(cell, "jobs", signal.SIGCONT)
            assert clicked_ns < PRESS_TO_STOP_NS, f"{clicked_ns / 1e6:.0f} ms"
            # Running again, the jobs service no longer runs the job: it was stopped.
            job = wait_for(
                lambda: job_where(operators.op1, "STOP-1", "Interrupted"), 15, what="STOP-1 held"
            )
            assert job["substate"] == "Suspended"
            assert operators.op1.post("/api/jobs/STOP-1/abort", json={}).status_code == 200

            # Round two, with the shortcut and a jobs service that answers: the job says who.
            operators.run_job(cell, "STOP-2", program=5, runs=LONG_RUNS)
            await page.locator("#jobs-title").click()  # the focus on the page, not in a field

            async def shortcut() -> None:
                await page.keyboard.press("F9")

            keyed_ns = await _press_and_measure(cell, shortcut)
            assert keyed_ns < PRESS_TO_STOP_NS, f"{keyed_ns / 1e6:.0f} ms"
            await expect(result).to_contain_text("Jobs service: job STOP-2 is Interrupted")
            history = job_of(operators.op1, "STOP-2")["history"]
            said = [entry["reason"] for entry in history if entry["state"] == "Interrupted"]
            assert said and said[0].startswith("the cell was stopped by op1 via web"), history
            assert operators.op1.post("/api/jobs/STOP-2/abort", json={}).status_code == 200
            # No script error and no CSP violation; what other routes answered while a service
            # was frozen is theirs to say (the browser logs each failed load as an error).
            assert [e for e in errors if not e.startswith("Failed to load resource")] == []
            assert [line for line in failed if line.endswith(STOP)] == []
        finally:
            await context.close()
