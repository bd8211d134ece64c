"""index.html in Chromium, opened as a file with no network: what an auditor sees."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from playwright.async_api import ConsoleMessage, Dialog, Page, Request, expect

from drills._report import write_report
from drills._results import Lane, Outcome, RunResult, TimelineEvent

from .report_support import XSS, estop_drill, sample_run

# Every pair of label boxes in one timeline that overlap (a few px of slack for glyph bounds).
_OVERLAPS_JS = """svg => {
  const boxes = [...svg.querySelectorAll('text.label')].map(t => {
    const r = t.getBoundingClientRect();
    return {text: t.textContent, l: r.left, r: r.right, t: r.top, b: r.bottom};
  });
  const hits = [];
  for (let i = 0; i < boxes.length; i++)
    for (let j = i + 1; j < boxes.length; j++) {
      const a = boxes[i], b = boxes[j];
      if (a.l < b.r - 2 && b.l < a.r - 2 && a.t < b.b - 2 && b.t < a.b - 2)
        hits.push(a.text + ' / ' + b.text);
    }
  return hits;
}"""


class _Watch:
    """Console messages, page errors, dialogs and requests of a page from now on."""

    def __init__(self, page: Page) -> None:
        self.messages: list[str] = []
        self.requests: list[str] = []
        self.dialogs: list[str] = []
        page.on("console", self._on_console)
        page.on("pageerror", lambda error: self.messages.append(f"page error: {error}"))
        page.on("request", self._on_request)
        page.on("dialog", self._on_dialog)

    def _on_console(self, message: ConsoleMessage) -> None:
        if message.type in ("error", "warning"):
            self.messages.append(f"{message.type}: {message.text}")

    def _on_request(self, request: Request) -> None:
        self.requests.append(request.url)

    async def _on_dialog(self, dialog: Dialog) -> None:
        self.dialogs.append(dialog.message)
        await dialog.dismiss()


async def _open(page: Page, tmp_path: Path, run: RunResult | None = None) -> tuple[_Watch, str]:
    directory = tmp_path / "report"
    write_report(run or sample_run(), directory)
    url = (directory / "index.html").as_uri()
    watch = _Watch(page)
    await page.goto(url)
    return watch, url


async def test_the_page_loads_alone_with_no_console_message(page: Page, tmp_path: Path) -> None:
    watch, url = await _open(page, tmp_path)

    await expect(page.locator("#verdict")).to_have_text("FAILED · 1 of 3 drills passed")
    assert watch.messages == []
    assert watch.requests == [url]
    assert watch.dialogs == []
    # Readable on the 1280x800 panel: nothing wider than the screen.
    assert await page.evaluate("document.documentElement.scrollWidth") <= 1280


async def test_each_drill_has_a_timeline_with_marks(page: Page, tmp_path: Path) -> None:
    await _open(page, tmp_path)

    sections = page.locator("section.drill")
    await expect(sections).to_have_count(3)
    for i in range(3):
        timeline = sections.nth(i).locator("svg.timeline")
        await expect(timeline).to_have_count(1)
        await expect(timeline).to_be_visible()
        assert await timeline.locator(".mark").count() > 0
        box = await timeline.bounding_box()
        assert box is not None and box["width"] > 1000 and box["height"] > 200
        assert await timeline.evaluate(_OVERLAPS_JS) == []
    estop = sections.nth(0).locator("svg.timeline")
    await expect(estop).to_have_attribute("role", "img")
    await expect(estop.locator("> title")).to_have_text("Timeline of drill estop-mid-cycle")
    # 30 events, 4 actions, 8 expectations and the drill's end: each a mark, detail on hover.
    await expect(estop.locator("g.mark")).to_have_count(30 + 4 + 8 + 1)
    await expect(
        estop.locator("g.mark.abnormal > title", has_text="RESUME refused (2)")
    ).to_have_count(1)
    # The safety lane shows NOT OK from the e-stop until it was cleared, in the abnormal colour.
    await expect(estop.locator("rect.segment.abnormal")).to_have_count(2)  # safety, robot
    ticks = await estop.locator("text.tick-label").all_text_contents()
    assert ticks[:3] == ["0", "500", "1000"]


async def test_reaction_times_are_printed(page: Page, tmp_path: Path) -> None:
    await _open(page, tmp_path)

    estop = page.locator("#drill-1")
    for sentence in (
        "inject estop → safety ok=false in 14 ms; limit 1000 ms",
        "inject estop → alarm estop_tripped active=true latched=true in 61 ms; limit 1000 ms",
        "inject estop → job j1 Interrupted/Held in 340 ms; limit 2000 ms",
        "clear estop → safety ok=true in 18 ms; limit 1000 ms",
    ):
        await expect(estop.get_by_text(sentence, exact=True)).to_be_visible()
    row = estop.locator("#drill-1-step-2")
    await expect(row.locator("td")).to_have_text(
        [
            "2",
            "18",
            "expect.safety",
            "expect safety ok=false within 1000 msinject estop → safety ok=false in 14 ms; "
            "limit 1000 ms",
            "passed",
            "14 ms",
            "1000 ms",
        ]
    )


async def test_the_failed_step_shows_expected_and_observed_side_by_side(
    page: Page, tmp_path: Path
) -> None:
    await _open(page, tmp_path)

    failure = page.locator("#drill-2-step-3-failure")
    await expect(failure).to_be_visible()
    await expect(failure).to_contain_text("Step 3 (line 16) did not hold")
    await expect(failure).to_contain_text("job j2 is Interrupted/Suspended, not Ended")
    await expect(failure.locator(".differences li")).to_have_text(
        ['state: expected "Ended", observed "Interrupted"']
    )
    expected = failure.locator(".expected pre")
    observed = failure.locator(".observed pre")
    await expect(expected).to_have_text('{\n  "state": "Ended"\n}')
    await expect(observed).to_contain_text('"state": "Interrupted"')
    await expect(observed).to_contain_text('"substate": "Suspended"')
    left, right = await expected.bounding_box(), await observed.bounding_box()
    assert left is not None and right is not None
    assert left["y"] == right["y"] and left["x"] + left["width"] <= right["x"]
    await expect(page.locator("#drill-2 svg.timeline .mark.expect.failed")).to_contain_text(
        "FAILED: not held within 1500 ms"
    )
    await expect(page.locator("#drill-2 .ledger")).to_contain_text(
        "NOT VERIFIED: entry 1239: MAC does not match"
    )
    await expect(page.locator("#drill-3 .drill-message")).to_have_text(
        "setup: job j3 was not seen Running within 10 s (it stayed AllowedToStart)"
    )


async def test_a_script_in_a_drill_description_stays_text(page: Page, tmp_path: Path) -> None:
    watch, _ = await _open(page, tmp_path)

    facts = page.locator("#drill-3 .drill-facts dd").first
    await expect(facts).to_have_text(f'Kill the PLC gateway {XSS} & see "restart" <b>bold</b>')
    assert await page.evaluate("document.scripts.length") == 0
    assert await page.locator("#drill-3 b").count() == 0
    label = page.locator("#drill-3 svg.timeline .label", has_text="setup gave up")
    await expect(label).to_contain_text("<script>")
    assert watch.dialogs == []
    assert watch.messages == []


async def test_the_summary_links_to_each_drill(page: Page, tmp_path: Path) -> None:
    _, url = await _open(page, tmp_path)

    rows = page.locator("table.drills tbody tr")
    await expect(rows).to_have_count(3)
    await expect(rows.nth(1).locator("td")).to_have_text(
        ["power-loss-ends-job", "FAILED", "1.56 s", "4", "1 of 2", "drills/library/power-loss.toml"]
    )
    await rows.nth(1).get_by_role("link").click()
    await expect(page).to_have_url(url + "#drill-2")
    await expect(page.locator("#drill-2-title")).to_be_in_viewport()


async def test_printed_each_drill_starts_a_page_on_white(page: Page, tmp_path: Path) -> None:
    await _open(page, tmp_path)

    await page.emulate_media(media="print")

    styles = await page.evaluate(
        """() => ({
          body: getComputedStyle(document.body).backgroundColor,
          breaks: [...document.querySelectorAll('section.drill')]
            .map(s => getComputedStyle(s).breakBefore),
        })"""
    )
    assert styles == {"body": "rgb(255, 255, 255)", "breaks": ["page", "page", "page"]}


async def test_a_dense_lane_keeps_every_mark_and_no_label_overlaps(
    page: Page, tmp_path: Path
) -> None:
    # A chattering input: 120 alarm events in 300 ms, more than labels fit.
    chatter = tuple(
        TimelineEvent(
            200.0 + 2.5 * i, Lane.ALARM, f"door_chatter {'raised' if i % 2 else 'cleared'}"
        )
        for i in range(120)
    )
    drill = dataclasses.replace(estop_drill(), timeline=estop_drill().timeline + chatter)
    await _open(page, tmp_path, dataclasses.replace(sample_run(), drills=(drill,)))

    timeline = page.locator("svg.timeline")
    alarms = timeline.locator("g.mark[data-lane='alarm']")
    await expect(alarms).to_have_count(120 + 6)
    await expect(alarms.locator("> title", has_text="door_chatter raised")).to_have_count(60)
    assert await timeline.evaluate(_OVERLAPS_JS) == []


async def test_the_page_forbids_itself_scripts_and_requests(page: Page, tmp_path: Path) -> None:
    # Defence in depth behind the escaping: were markup ever to slip through, it could not run
    # and could not fetch (the page's own Content-Security-Policy, wherever it is opened).
    watch, url = await _open(page, tmp_path)

    async with page.expect_event("requestfailed") as refused:
        ran = await page.evaluate(
            """() => {
              const script = document.createElement('script');
              script.textContent = 'window.ran = true';
              document.body.append(script);
              const image = document.createElement('img');
              image.src = 'http://127.0.0.1:9/beacon.png';
              document.body.append(image);
              return window.ran === true;
            }"""
        )

    assert ran is False
    request = await refused.value
    assert (request.url, request.failure) == ("http://127.0.0.1:9/beacon.png", "csp")
    assert watch.requests == [url, request.url]
    assert any("Content Security Policy" in message for message in watch.messages)


async def test_a_drill_that_never_started_still_has_its_section(page: Page, tmp_path: Path) -> None:
    nothing = dataclasses.replace(
        estop_drill(),
        name="never-started",
        duration_ms=0.0,
        outcome=Outcome.ERROR,
        steps=(),
        timeline=(),
        ledger=None,
        message="the cell did not answer at http://127.0.0.1:8080 within 30 s",
    )
    watch, url = await _open(page, tmp_path, dataclasses.replace(sample_run(), drills=(nothing,)))

    await expect(page.locator("#verdict")).to_have_text("FAILED · 0 of 1 drills passed")
    timeline = page.locator("#drill-1 svg.timeline")
    await expect(timeline).to_be_visible()
    await expect(timeline.locator("g.mark.end.error > title")).to_contain_text("did not answer")
    await expect(timeline.locator("text.none")).to_have_count(8)
    await expect(page.locator("#drill-1 table.steps")).to_contain_text("No step ran.")
    assert watch.messages == []
    assert watch.requests == [url]
