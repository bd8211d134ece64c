"""The overview, approvals and alarms pages at 1280x800 (a 10-inch panel, landscape) and 800x1280
(the same panel upright), filled with a pending approval, active alarms, an unsafe banner and a
held control seat with a request: a screenshot of each is written to a folder, and no element is
cut off or overlaps another (checked on element boxes, not pixels), the cell Stop included."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from playwright.async_api import Browser, ViewportSize, expect

from tests.conftest import ROOT, RunningCell, wait_for
from tests.web.browser_support import log_in

pytestmark = pytest.mark.timeout(120)

SIZES = [ViewportSize(width=1280, height=800), ViewportSize(width=800, height=1280)]
PAGES = {"overview": "/", "approvals": "/approvals", "alarms": "/alarms"}

# Where the screenshots go: CELL_SCREENSHOT_DIR, or build/screenshots in the checkout.
SHOTS = Path(os.environ.get("CELL_SCREENSHOT_DIR", ROOT / "build" / "screenshots"))

# Run in the page: every visible element a person reads or touches, with its box; then the
# problems: wider than the window, outside it, text cut off inside its own box, or overlapping
# another such element that is neither its ancestor nor its descendant.
_PROBLEMS = """() => {
  const selector = "h1, h2, h3, p, a, button, input, select, textarea, label, dt, dd, th, " +
    "td, li, strong, figcaption, summary, legend, [role=status], [role=alert], [role=note], " +
    ".shape, svg";
  const inClosedDialog = (el) => el.closest("dialog") !== null && !el.closest("dialog").open;
  const shown = [...document.querySelectorAll(selector)].filter((el) => {
    if (inClosedDialog(el) || el.closest("[hidden]")) return false;
    const box = el.getBoundingClientRect();
    return box.width > 0 && box.height > 0 && getComputedStyle(el).visibility !== "hidden";
  });
  const problems = [];
  const name = (el) => el.id ? `#${el.id}` :
    `${el.tagName.toLowerCase()}${el.className && typeof el.className === "string" ?
      "." + el.className.trim().split(/\\s+/).join(".") : ""}("${(el.textContent || "")
      .trim().slice(0, 30)}")`;
  const width = document.documentElement.clientWidth;
  if (document.documentElement.scrollWidth > width + 1) {
    problems.push(`the page is ${document.documentElement.scrollWidth}px wide in ${width}px`);
  }
  const boxes = shown.map((el) => [el, el.getBoundingClientRect()]);
  for (const [el, box] of boxes) {
    if (box.left < -1 || box.right > width + 1) {
      problems.push(`${name(el)} is outside the window (${box.left}..${box.right} of ${width})`);
    }
    const style = getComputedStyle(el);
    if (style.display !== "inline" && el.scrollWidth > el.clientWidth + 1 &&
        el.clientWidth > 0 && !["INPUT", "SELECT", "TEXTAREA"].includes(el.tagName)) {
      problems.push(`${name(el)} is cut off: ${el.scrollWidth}px of text in ${el.clientWidth}px`);
    }
  }
  for (let i = 0; i < boxes.length; i++) {
    const [a, boxA] = boxes[i];
    for (let j = i + 1; j < boxes.length; j++) {
      const [b, boxB] = boxes[j];
      if (a.contains(b) || b.contains(a)) continue;
      const x = Math.min(boxA.right, boxB.right) - Math.max(boxA.left, boxB.left);
      const y = Math.min(boxA.bottom, boxB.bottom) - Math.max(boxA.top, boxB.top);
      if (x > 1 && y > 1) {
        problems.push(`${name(a)} overlaps ${name(b)} by ${Math.round(x)}x${Math.round(y)}px`);
      }
    }
  }
  return problems;
}"""


def _fill_the_cell(cell: RunningCell) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    wait_for(lambda: cell.status()["safety"]["ok"], 10, what="a safe cell")
    op1 = cell.client("op1", "op1-sim")
    assert op1.post(
        "/api/jobs",
        json={"id": "LAYOUT-1", "name": "Pallet pattern B", "program": 2, "runs_planned": 4},
    ).is_success
    assert op1.post("/api/jobs/LAYOUT-1/start").is_success
    wait_for(lambda: op1.get("/api/approvals").json(), 10, what="a pending approval")
    cell.mockplc("inject", "guard-open")
    cell.mockplc("inject", "light-curtain")
    wait_for(lambda: len(op1.get("/api/alarms").json()) >= 2, 5, what="active alarms")


async def test_the_main_pages_fit_both_panel_orientations(
    running_cell: RunningCell, browser: Browser
) -> None:
    _fill_the_cell(running_cell)
    base_url = running_cell.base_url
    asker = await browser.new_context()
    try:
        asking = await asker.new_page()
        await log_in(asking, base_url, "op2")
        found: dict[str, list[str]] = {}
        for size in SIZES:
            context = await browser.new_context(viewport=size)
            try:
                page = await context.new_page()
                await log_in(page, base_url, "op1")
                await page.locator("#seat-take").click()
                await expect(page.locator("#seat-text")).to_contain_text("You have control")
                if size is SIZES[0]:
                    await asking.locator("#seat-ask").click()
                await expect(page.locator("#seat-requests button")).to_have_count(1)
                for label, path in PAGES.items():
                    await page.goto(base_url + path)
                    await expect(page.locator("#safety-banner")).to_have_attribute(
                        "data-ok", "false"
                    )
                    if label == "approvals":
                        await expect(page.locator("#approvals li")).to_have_count(1)
                    if label == "alarms":
                        await expect(page.locator("#alarm-rows tr")).not_to_have_count(0)
                    await expect(page.locator("#seat-requests button")).to_have_count(1)
                    # The cell Stop is on the page, a glove's size; the check below sees it too.
                    stop = await page.locator("#cell-stop").bounding_box()
                    assert stop is not None and stop["height"] >= 56, (label, size, stop)
                    shot = SHOTS / f"{label}-{size['width']}x{size['height']}.png"
                    await page.screenshot(path=str(shot), full_page=True)
                    assert shot.stat().st_size > 10_000
                    problems: list[str] = await page.evaluate(_PROBLEMS)
                    if problems:
                        found[shot.name] = problems
                # The check sees a broken layout: a banner word moved over the notice (the CSP
                # forbids a style sheet from the test; the CSS object model is allowed).
                await page.evaluate(
                    """() => Object.assign(document.getElementById("banner-state").style,
                        {position: "absolute", top: "0", left: "0", width: "3000px"})"""
                )
                broken: list[str] = await page.evaluate(_PROBLEMS)
                assert any("overlaps #banner-state" in problem for problem in broken), broken
                assert any("wide in" in problem for problem in broken), broken
                await page.reload()
                await page.locator("#seat-release").click()
                await expect(page.locator("#seat-text")).to_have_text(
                    "Nobody has control of the cell"
                )
            finally:
                await context.close()
    finally:
        await asker.close()
        running_cell.mockplc("clear", "guard-open")
        running_cell.mockplc("clear", "light-curtain")
    assert found == {}
