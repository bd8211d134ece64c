"""The whole standard drill library against a real `cell run --sim`, as CI runs it once: every
drill passes, and its report opens in Chromium with a timeline and reaction times per drill.

`python -m drills run --all` starts its own simulated cell (the runner's default), runs every
drill of drills/library on it and writes the report to build/drill-report, where it is kept for
whoever reads the CI run.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from playwright.async_api import ConsoleMessage, Page

from drills._library import library
from drills._model import SERVICES
from tests.conftest import ROOT

REPORT_DIR = ROOT / "build" / "drill-report"
# The goal is under 3 minutes on the 2-core CI machine; this only stops a run that hangs.
RUN_TIMEOUT_S = 600
REACTION = re.compile(r"in \d+(\.\d)? ms; limit \d+ ms")

pytestmark = pytest.mark.timeout(RUN_TIMEOUT_S + 120)


@dataclass(frozen=True)
class LibraryRun:
    """One `python -m drills run --all`: what it printed and how long it took."""

    returncode: int
    output: str
    wall_s: float


@pytest.fixture(scope="module")
def library_run() -> LibraryRun:
    """Run the whole standard library once for this module's tests."""
    # The report of this run only: nothing of an earlier run (its pages, its cell log) is left.
    shutil.rmtree(REPORT_DIR, ignore_errors=True)
    started = time.monotonic()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "drills",
            "run",
            "--all",
            "--report",
            str(REPORT_DIR),
            "--progress",
            "text",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
        check=False,
    )
    wall_s = time.monotonic() - started
    output = f"--- stdout\n{done.stdout}\n--- stderr\n{done.stderr}"
    return LibraryRun(done.returncode, output, wall_s)


def library_names() -> list[str]:
    """The names of the drills shipped in drills/library."""
    return [drill.name for drill in library()]


def test_the_library_is_complete() -> None:
    names = library_names()
    assert len(names) >= 29, names
    for name in ("estop-mid-cycle", "modbus-exception-storm", "service-crash-mid-approval"):
        assert name in names
    kills = [n for n in names if n.startswith("kill-") and n.endswith("-mid-cycle")]
    assert len(kills) == len(SERVICES), "SIGKILL of each service mid-cycle"


def test_every_standard_drill_passes(library_run: LibraryRun) -> None:
    assert library_run.returncode == 0, (
        f"drill run exited {library_run.returncode} after {library_run.wall_s:.0f} s\n"
        + library_run.output
    )
    for name in library_names():
        assert name in library_run.output, f"{name} is not in the progress lines"


async def test_the_report_shows_a_timeline_and_reaction_times_per_drill(
    library_run: LibraryRun, page: Page
) -> None:
    index = REPORT_DIR / "index.html"
    assert index.is_file(), f"no report at {index}\n{library_run.output}"
    problems: list[str] = []

    def on_console(message: ConsoleMessage) -> None:
        if message.type in ("error", "warning"):
            problems.append(f"{message.type}: {message.text}")

    page.on("console", on_console)
    page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
    await page.goto(Path(index).as_uri())
    await page.wait_for_load_state("load")

    names = library_names()
    timelines = page.locator("svg.timeline")
    assert await timelines.count() == len(names)
    for position in range(len(names)):
        svg = timelines.nth(position)
        marks = await svg.locator("g.mark").count()
        assert marks > 0, f"timeline {position + 1} has no marks"
        assert await svg.locator("g.mark.action").count() > 0, f"timeline {position + 1}"
        assert await svg.locator("g.expectation").count() > 0, f"timeline {position + 1}"

    sections = page.locator("section.drill")
    assert await sections.count() == len(names)
    for position in range(len(names)):
        section = sections.nth(position)
        title = await section.locator("h2").inner_text()
        assert "PASSED" in title.upper(), title
        assert await section.get_attribute("class") == "drill passed", title
        text = await section.inner_text()
        assert REACTION.search(text), f"no reaction time printed in {title}"
    shown = await page.locator("section.drill h2").all_inner_texts()
    for name in names:
        assert any(name in heading for heading in shown), f"{name} is not in the report"
    assert problems == [], problems
