"""The drills page (issue 13): in `--sim`, a supervisor runs "estop-mid-cycle", watches its steps
arrive live and the drill pass, and opens the report; a viewer is refused the page and has no
link to it; outside `--sim` the page and its API do not exist (404).

The browser test runs a real `cell run --sim` with the real drill runner behind the launcher's
drill bench. The HTTP tests run the console app on a real drill host (`cell._launcher_drills`)
whose runner is the stand-in of tests/cell/drills_standin.py.
"""

from __future__ import annotations

import asyncio
import json
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI
from playwright.async_api import Page, expect

from cell import Settings
from cell._clock import SystemClock
from cell._launcher_drills import DrillHost
from cell._types import AuditEntryDraft
from tests.conftest import ROOT, RunningCell, free_port, start_cell, wait_for
from tests.web.web_support import Feeds, Services, log_in
from web import create_app
from web._drills import REPORT_CSP

STANDIN = Path(__file__).resolve().parents[1] / "cell" / "drills_standin.py"
ESTOP = "estop-mid-cycle"

# Every route of the drills page; none may exist outside --sim.
DRILL_ROUTES = (
    ("GET", "/drills"),
    ("GET", "/api/drills"),
    ("GET", "/api/drills/current"),
    ("POST", "/api/drills/runs"),
    ("POST", "/api/drills/runs/20261218T120000Z-abcdef/cancel"),
    ("GET", "/api/drills/runs/20261218T120000Z-abcdef/events"),
    ("GET", "/api/drills/runs/20261218T120000Z-abcdef/report"),
    ("GET", "/api/drills/runs/20261218T120000Z-abcdef/report.json"),
    ("GET", "/api/drills/runs/20261218T120000Z-abcdef/junit.xml"),
)


@pytest.fixture
async def bench(tmp_path: Path) -> AsyncIterator[DrillHost]:
    """The launcher's drill host, on the stand-in runner."""
    host = DrillHost(
        console_url="http://127.0.0.1:1",
        state_dir=tmp_path,
        runner=(sys.executable, str(STANDIN)),
        cancel_grace_s=2.0,
    )
    try:
        yield host
    finally:
        await host.aclose()


def _app(
    feeds: Feeds,
    services: Services,
    recorded: list[AuditEntryDraft],
    *,
    sim: bool,
    drills: DrillHost | None,
) -> FastAPI:
    async def record(draft: AuditEntryDraft) -> int:
        recorded.append(draft)
        return len(recorded)

    return create_app(
        safety=feeds.safety,
        cell=feeds.cell,
        sim=sim,
        identity=services.identity,
        approvals=services.desk,
        jobs=services.jobs,
        alarms=services.alarms,
        audit=services.audit,
        secret=secrets.token_bytes(32),
        # The event stream polls the bench on this clock: a real one, the runner is real.
        clock=SystemClock(),
        record=record,
        stop=services.stop,
        drills=drills,
    )


@pytest.fixture
async def drills_client(
    feeds: Feeds, services: Services, recorded: list[AuditEntryDraft], bench: DrillHost
) -> AsyncIterator[httpx.AsyncClient]:
    """An in-process client of a simulated console that holds the drill bench."""
    app = _app(feeds, services, recorded, sim=True, drills=bench)
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://console") as client:
        yield client


def _events(body: str) -> list[tuple[str, dict[str, object]]]:
    """The named events of an SSE body, with their JSON."""
    found = []
    for block in body.split("\n\n"):
        fields = dict(
            line.split(": ", 1) for line in block.splitlines() if ": " in line and line[0] != ":"
        )
        if "event" in fields:
            found.append((fields["event"], json.loads(fields["data"])))
    return found


# ----------------------------------------------------------------- outside --sim: no such page


@pytest.mark.parametrize("sim", [False, True], ids=["not-sim-with-a-bench", "sim-without-bench"])
async def test_without_sim_and_bench_the_drills_routes_do_not_exist(
    feeds: Feeds,
    services: Services,
    recorded: list[AuditEntryDraft],
    bench: DrillHost,
    sim: bool,
) -> None:
    # Outside --sim the launcher grants no bench; even if one were handed in, no route appears.
    app = _app(feeds, services, recorded, sim=sim, drills=None if sim else bench)
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://console") as client:
        anonymous = [
            (await client.request(method, path)).status_code for method, path in DRILL_ROUTES
        ]
        admin = await log_in(client, "admin")
        as_admin = [
            (await client.request(method, path, headers={"X-CSRF-Token": admin.csrf})).status_code
            for method, path in DRILL_ROUTES
        ]
        schema = (await client.get("/openapi.json")).json()
        overview = (await client.get("/")).text

    assert anonymous == [404] * len(DRILL_ROUTES)
    assert as_admin == [404] * len(DRILL_ROUTES)
    assert not [path for path in schema["paths"] if "drill" in path]
    assert 'href="/drills"' not in overview
    assert not (Path(bench._state_dir) / "drill-reports").exists()


@pytest.fixture
def real_cell_outside_sim(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """`cell run --config FILE` without --sim: a mock PLC started apart, as a real PLC would be,
    and the MES server's certificate made first; (console URL, state folder)."""
    state = tmp_path / "state"
    web_port, opcua_port, plc_port = free_port(), free_port(), free_port()
    config = tmp_path / "cell.toml"
    config.write_text(
        f'state_dir = "{state}"\n[web]\nhost = "127.0.0.1"\nport = {web_port}\n'
        f'[opcua]\nhost = "127.0.0.1"\nport = {opcua_port}\n'
        f'[plc]\nprotocol = "modbus"\nhost = "127.0.0.1"\nport = {plc_port}\n'
    )
    control = Path(tempfile.mkdtemp(prefix="cell-test-", dir="/tmp"))
    python = [sys.executable, "-m"]
    with (tmp_path / "mock.log").open("w") as mock_log:
        mock = subprocess.Popen(
            [
                *python,
                "mockplc",
                "serve",
                "--address",
                "127.0.0.1",
                "--port",
                str(plc_port),
                "--control",
                str(control / "control.sock"),
            ],
            stdout=mock_log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
    log = tmp_path / "cell-run.log"
    cell: subprocess.Popen[bytes] | None = None
    try:
        subprocess.run(
            [*python, "cell", "certs", "init", "--state-dir", str(state)],
            check=True,
            capture_output=True,
            cwd=ROOT,
            timeout=60,
        )
        with log.open("w") as out:
            cell = subprocess.Popen(
                [*python, "cell", "run", "--config", str(config)],
                stdout=out,
                stderr=subprocess.STDOUT,
                cwd=ROOT,
            )
        wait_for(
            lambda: "cell ready" in log.read_text() or cell.poll() is not None,  # type: ignore[union-attr]
            timeout_s=60,
            what="cell ready",
        )
        assert cell.poll() is None, log.read_text()[-4000:]
        yield f"http://127.0.0.1:{web_port}", state
    finally:
        for process in (cell, mock):
            if process is not None and process.poll() is None:
                process.terminate()
                try:
                    process.wait(timeout=12)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        shutil.rmtree(control, ignore_errors=True)


def test_a_real_cell_outside_sim_has_no_drills_page_and_grants_no_bench(
    real_cell_outside_sim: tuple[str, Path],
) -> None:
    base_url, state = real_cell_outside_sim
    with httpx.Client(base_url=base_url, timeout=10.0) as client:
        answers = {(m, p): client.request(m, p).status_code for m, p in DRILL_ROUTES}
        # The console is up and guards its real routes: they answer, and refuse.
        status = client.get("/api/status").status_code
        login = client.get("/login").status_code
        schema = client.get("/openapi.json").json()

    assert answers == dict.fromkeys(answers, 404)
    assert (status, login) == (401, 200)
    assert not [path for path in schema["paths"] if "drill" in path]
    # The launcher did not even hand the console the capability.
    ready = [
        json.loads(line)
        for line in (state / "logs" / "web.jsonl").read_text().splitlines()
        if '"service ready"' in line
    ]
    assert ready and all("drillBench" not in entry["holds"] for entry in ready)
    assert "identity" in ready[-1]["holds"]


# ----------------------------------------------------------------- in --sim, over HTTP


async def test_a_viewer_and_an_operator_are_refused_and_get_no_link(
    drills_client: httpx.AsyncClient,
) -> None:
    anonymous_page = await drills_client.get("/drills")
    anonymous_api = await drills_client.get("/api/drills")
    assert anonymous_page.status_code == 303 and anonymous_page.headers["location"] == "/login"
    assert anonymous_api.status_code == 401
    for user in ("viewer", "op1"):
        who = await log_in(drills_client, user)
        page = await who.get("/drills")
        api = await who.get("/api/drills")
        run = await who.post("/api/drills/runs", {"drills": [ESTOP]})
        overview = await who.get("/")

        assert page.status_code == 403 and "supervisor" in page.text
        assert api.status_code == 403 and run.status_code == 403
        assert 'href="/drills"' not in overview.text
        await drills_client.delete("/api/session", headers={"X-CSRF-Token": who.csrf})
    sup = await log_in(drills_client, "sup1")
    assert 'id="nav-drills" href="/drills"' in (await sup.get("/")).text


async def test_a_supervisor_runs_a_drill_and_reads_its_report(
    drills_client: httpx.AsyncClient, recorded: list[AuditEntryDraft]
) -> None:
    sup = await log_in(drills_client, "sup1")
    library = (await sup.get("/api/drills")).json()
    assert {"name": ESTOP, "description": library[0]["description"]} == library[0]

    started = await sup.post("/api/drills/runs", {"drills": [ESTOP]})
    assert started.status_code == 202, started.text
    run_id = started.json()["id"]
    # The stream ends with the run, so the in-process client returns it whole.
    events = _events((await sup.get(f"/api/drills/runs/{run_id}/events")).text)
    report = await sup.get(f"/api/drills/runs/{run_id}/report")
    as_json = await sup.get(f"/api/drills/runs/{run_id}/report.json")
    junit = await sup.get(f"/api/drills/runs/{run_id}/junit.xml")
    page = await sup.get("/drills")

    kinds = [data.get("event") if name == "progress" else name for name, data in events]
    assert kinds == ["run-start", "drill-start", "step", "step", "drill-end", "run-end", "finished"]
    assert events[3][1]["outcome"] == "passed" and events[3][1]["reaction_ms"] == 42.5
    assert events[-1][1] == {"exit_code": 0}
    assert report.status_code == 200 and report.text.startswith("<!doctype html>")
    assert report.headers["content-security-policy"] == REPORT_CSP
    assert "script-src" not in REPORT_CSP and "'unsafe-inline'" in REPORT_CSP
    assert as_json.json() == {"passed": True}
    assert as_json.headers["content-disposition"] == f'attachment; filename="drills-{run_id}.json"'
    assert junit.headers["content-disposition"].startswith("attachment;")
    assert page.status_code == 200 and 'id="run-all"' in page.text
    # Who ran which drills, in the ledger.
    entry = next(d for d in recorded if d.action == "web.drill_run")
    assert entry.person == "sup1" and entry.result == "started"
    assert entry.parameters["run"] == run_id and entry.parameters["drills"] == [ESTOP]


async def test_a_name_outside_the_library_and_a_second_run_are_refused(
    drills_client: httpx.AsyncClient, recorded: list[AuditEntryDraft]
) -> None:
    admin = await log_in(drills_client, "admin")

    unknown = await admin.post("/api/drills/runs", {"drills": ["../../../bin/sh"]})
    no_csrf = await drills_client.post("/api/drills/runs", json={"drills": [ESTOP]})
    slow = await admin.post("/api/drills/runs", {"drills": ["slow"]})
    busy = await admin.post("/api/drills/runs", {"drills": [ESTOP]})
    current = (await admin.get("/api/drills/current")).json()
    bad_id = await admin.get("/api/drills/runs/..%2F..%2Fetc/report")
    cancelled = await admin.post(f"/api/drills/runs/{slow.json()['id']}/cancel")

    assert unknown.status_code == 422 and "not in the drill library" in unknown.json()["error"]
    assert no_csrf.status_code == 403
    assert slow.status_code == 202
    assert busy.status_code == 409 and "one run at a time" in busy.json()["error"]
    assert current == {"id": slow.json()["id"], "running": True, "drills": ["slow"]}
    assert bad_id.status_code in (404, 422)
    assert cancelled.json() == {"cancelled": True}
    assert [d.parameters["drills"] for d in recorded if d.action == "web.drill_run"] == [["slow"]]


# ----------------------------------------------------------------- the real cell, in Chromium


async def _log_in(page: Page, base_url: str, user: str, password: str) -> None:
    await page.goto(f"{base_url}/login")
    await page.fill("#username", user)
    await page.fill("#password", password)
    await page.click("button[type=submit]")
    await page.wait_for_url(f"{base_url}/")


@pytest.fixture
def sim_cell(sim_settings: Settings, tmp_path: Path) -> RunningCell:
    """`cell run --sim` for the browser test."""
    with start_cell(sim_settings, tmp_path / "cell-run.log") as cell:
        yield cell  # type: ignore[misc]


async def test_a_supervisor_runs_estop_mid_cycle_and_a_viewer_cannot(
    sim_cell: RunningCell, page: Page
) -> None:
    base = sim_cell.base_url
    await _log_in(page, base, "sup1", "sup1-sim")
    await page.click("#nav-drills")
    await page.wait_for_url(f"{base}/drills")
    row = page.locator("#drill-rows tr", has=page.get_by_role("rowheader", name=ESTOP, exact=True))
    await expect(row).to_have_count(1)

    # Note when each step appears and when the drill's verdict does.
    await page.evaluate(
        """() => {
          window.seen = [];
          new MutationObserver((changes) => {
            for (const change of changes) {
              if (change.target.classList && change.target.classList.contains("drill-state")) {
                window.seen.push({what: "verdict", t: performance.now()});
              }
              for (const node of change.addedNodes) {
                if (node.classList && node.classList.contains("drill-step")) {
                  window.seen.push({what: "step", t: performance.now()});
                }
              }
            }
          }).observe(document.getElementById("run-drills"), {childList: true, subtree: true});
        }"""
    )

    await row.get_by_role("button", name=f"Run {ESTOP}").click()

    drill = page.locator(f'.run-drill[data-drill="{ESTOP}"]')
    await expect(drill.locator(".drill-state")).to_have_text(re.compile("^PASSED"), timeout=120_000)
    # Live: the steps came one by one while the drill ran, not in one burst at its end.
    seen = await page.evaluate("window.seen")
    steps_t = [event["t"] for event in seen if event["what"] == "step"]
    verdict_t = next(event["t"] for event in seen if event["what"] == "verdict")
    assert len(steps_t) >= 2 and max(steps_t) <= verdict_t, seen
    assert verdict_t - min(steps_t) > 300, f"every step came at the end: {seen}"
    steps = drill.locator(".drill-step")
    assert await steps.count() >= 2
    texts = await steps.all_text_contents()
    assert any("reacted in" in text for text in texts), texts
    assert all(re.match("^(PASSED|done)", text) for text in texts), texts
    await expect(page.locator("#run-state")).to_have_text(re.compile("Run PASSED"))
    await expect(page.locator("#run-links")).to_be_visible()
    async with page.context.expect_page() as opened:
        await page.click("#report-open")
    report = await opened.value
    await report.wait_for_load_state()
    assert ESTOP in await report.content()
    async with page.expect_download() as downloading:
        await page.click("#report-json")
    download = await downloading.value
    saved = await download.path()
    assert json.loads(await asyncio.to_thread(Path(saved).read_text))

    viewer_context = await page.context.browser.new_context()  # type: ignore[union-attr]
    viewer = await viewer_context.new_page()
    await _log_in(viewer, base, "viewer", "viewer-sim")
    assert await viewer.locator("#nav-drills").count() == 0
    refused = await viewer.goto(f"{base}/drills")
    assert refused is not None and refused.status == 403
    await viewer_context.close()
