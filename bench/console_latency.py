"""`python -m bench.console_latency`: from a PLC change to the operator's browser showing it.

A simulated cell runs in this process's launcher; Debian's Chromium shows the console's overview
as the sim viewer. The mock PLC's guard door is opened and closed at random phases of the poll
cycle; each change alters the safety reasons the page's banner shows. The time is taken on both
sides of the same wall clock: just before the change is sent to the mock, and in the page, by a
MutationObserver on the banner, when the words change. Baseline: the PLC poll period. Bounded by
`--rounds`.
"""

from __future__ import annotations

import argparse
import asyncio
import random
import statistics
import time

import capnp
from playwright.async_api import async_playwright

from bench._support import control, pct, sim_settings
from cell._launcher import Launcher

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-sync"]

# Installed in the page: every change of the banner's words, with the page's wall time in ms.
_OBSERVE = """() => {
  window.benchChanges = [];
  const target = document.getElementById("banner-reasons");
  new MutationObserver(() => {
    window.benchChanges.push([performance.timeOrigin + performance.now(), target.textContent]);
  }).observe(target, {childList: true, characterData: true, subtree: true});
}"""


async def _measure(rounds: int) -> list[tuple[str, str, str]]:
    settings = sim_settings("cell-bench-console-")
    poll_ms = float(settings.poll_period_ms)
    base_url = f"http://127.0.0.1:{settings.web_port}"
    samples: list[float] = []
    async with Launcher(settings), async_playwright() as playwright:
        browser = await playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = await browser.new_page()
        await page.goto(base_url + "/login")
        await page.locator("#username").fill("viewer")
        await page.locator("#password").fill("viewer-sim")
        await page.locator("#login-submit").click()
        await page.wait_for_url(base_url + "/")
        await page.wait_for_function("document.body.dataset.connection === 'live'")
        await page.evaluate(_OBSERVE)
        for index in range(rounds):
            opening = index % 2 == 0
            await asyncio.sleep(0.2 + random.random() * poll_ms / 1000)
            seen = await page.evaluate("window.benchChanges.length")
            sent_ms = time.time() * 1000
            fault: dict[str, object] = {"op": "clear", "kind": "guard-open"}
            if opening:
                fault = {"op": "inject", "kind": "guard-open", "args": {}}
            answer = await control(settings.mockplc_control, fault)
            if not answer.get("ok", True):
                raise RuntimeError(f"the mock PLC refused {fault}: {answer}")
            await page.wait_for_function(
                "([seen, door]) => window.benchChanges.slice(seen).some("
                "  ([, text]) => text.includes('Guard door open') === door)",
                arg=[seen, opening],
                timeout=5000,
            )
            changes = await page.evaluate("window.benchChanges")
            shown_ms = next(
                at for at, text in changes[seen:] if ("Guard door open" in text) == opening
            )
            samples.append(shown_ms - sent_ms)
        await browser.close()
    median = statistics.median(samples)
    p99 = pct(samples, 0.99)
    return [
        ("PLC poll period (baseline)", f"{poll_ms:.1f} ms", "1.00"),
        (
            f"PLC change to browser, median (n={len(samples)})",
            f"{median:.1f} ms",
            f"{median / poll_ms:.2f}",
        ),
        ("PLC change to browser, p99", f"{p99:.1f} ms", f"{p99 / poll_ms:.2f}"),
        ("PLC change to browser, max", f"{max(samples):.1f} ms", f"{max(samples) / poll_ms:.2f}"),
    ]


def main() -> None:
    """Measure and print the table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=100, help="door changes to time")
    args = parser.parse_args()
    rows = asyncio.run(capnp.run(_measure(max(4, min(args.rounds, 1000)))))
    width = max(len(r[0]) for r in rows)
    print(f"{'measurement':<{width}}  {'value':>10}  ratio to poll period")
    for name, value, ratio in rows:
        print(f"{name:<{width}}  {value:>10}  {ratio}")


if __name__ == "__main__":
    main()
