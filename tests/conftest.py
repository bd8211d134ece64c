"""Fixtures shared by the whole suite: free ports, settings for a simulated cell, running cells.

They build on one another: `sim_settings` → `running_cell` (the real `cell run --sim` as a
subprocess) or `launcher` (the launcher in the test's own event loop, for tests that need to hold
a capability themselves).
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from playwright.async_api import Browser, Page, ViewportSize, async_playwright

from cell import Settings
from cell._childproc import watch_children_on_the_loop
from cell._gc import collect_on_the_loop_only

ROOT = Path(__file__).resolve().parent.parent

# Tests run launchers and child processes in this very process: no watcher thread per child,
# whose garbage collection could finalize Cap'n Proto objects off their loop (cell/_childproc.py).
watch_children_on_the_loop()
# The garbage collector runs on the main thread between tests (and on a launcher's loop), never
# on a worker thread, where finalizing a Cap'n Proto object aborts pytest (cell/_gc.py).
collect_on_the_loop_only()


def pytest_runtest_teardown(item: pytest.Item) -> None:
    """Collect the test's cyclic garbage on the main thread."""
    gc.collect()


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
# A 10-inch panel at 1280x800, the console's design target.
VIEWPORT = ViewportSize(width=1280, height=800)


@pytest.fixture
async def browser() -> AsyncIterator[Browser]:
    """Debian's Chromium, headless; Playwright's own browser download does not work here."""
    if not os.access(CHROMIUM, os.X_OK):
        pytest.fail(f"{CHROMIUM} is missing: `make setup` installs it (apt-get install chromium)")
    async with async_playwright() as playwright:
        browser = await playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            await browser.close()


@pytest.fixture
async def page(browser: Browser) -> AsyncIterator[Page]:
    """A fresh page at the panel's size."""
    context = await browser.new_context(viewport=VIEWPORT)
    page = await context.new_page()
    try:
        yield page
    finally:
        await context.close()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_for(predicate, timeout_s: float, interval_s: float = 0.02, what: str = "condition"):  # type: ignore[no-untyped-def]
    """Poll `predicate` until it returns something truthy; fail with `what` after the timeout."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last value: {last!r}")


def make_sim_settings(state_dir: Path, plc_protocol: str = "modbus") -> Settings:
    """Settings for a simulated cell on free loopback ports, with its own state folder.

    PLC data may be 500 ms old before it reads as stale (200 ms by default): these cells run
    beside Chromium, other cells and pytest on two cores, and a stall of a few hundred ms would
    trip safety mid-run (seen in CI). The default limit is what tests/gateways/plc checks. For
    the same reason a drive's heartbeat may be 1.5 s old before it is lost (300 ms by default)
    and a copy of the drive board 1 s old: a stall of the mock or the gateway on loaded cores
    latched a heartbeat loss of both drives nobody injected, and that cell then ran no job."""
    # A fresh folder every time (mode 0700), short enough for a Unix socket path; a name made
    # of the pid and a free port collided once, when the kernel handed the same port out twice.
    control_dir = Path(tempfile.mkdtemp(prefix="cell-test-", dir="/tmp"))
    atexit.register(shutil.rmtree, control_dir, True)
    return Settings(
        sim=True,
        state_dir=str(state_dir),
        web_port=free_port(),
        opcua_port=free_port(),
        plc_port=free_port(),
        mockplc_opcua_port=free_port(),
        mockplc_can_port=free_port(),
        mockplc_control=str(control_dir / "control.sock"),
        plc_protocol=plc_protocol,
        plc_data_age_limit_ms=500,
        canopen_heartbeat_timeout_ms=1500,
        canopen_data_age_limit_ms=1000,
    )


@pytest.fixture
def plc_protocol() -> str:
    """The PLC link of the test's cell; a module overrides it to run on OPC UA too."""
    return "modbus"


@pytest.fixture
def sim_settings(tmp_path: Path, plc_protocol: str) -> Settings:
    """Settings for one test's simulated cell."""
    return make_sim_settings(tmp_path / "state", plc_protocol)


@dataclass
class RunningCell:
    """A `cell run --sim` subprocess and how to reach it."""

    process: subprocess.Popen[str]
    settings: Settings
    log_path: Path
    _viewer: httpx.Client | None = None

    @property
    def base_url(self) -> str:
        """The console's URL."""
        return f"http://127.0.0.1:{self.settings.web_port}"

    def run_info(self) -> dict[str, object]:
        """The launcher's run file: pids, generations, restarts."""
        return dict(json.loads((Path(self.settings.state_dir) / "run.json").read_text()))

    def client(self, username: str = "viewer", password: str = "viewer-sim") -> httpx.Client:
        """An HTTP client logged in to the console (sim users exist only in --sim)."""
        client = httpx.Client(base_url=self.base_url, timeout=5.0)
        response = client.post("/api/session", json={"username": username, "password": password})
        assert response.status_code == 200, response.text
        client.headers["X-CSRF-Token"] = response.json()["csrf_token"]
        return client

    def status(self) -> dict[str, object]:
        """GET /api/status as the sim viewer."""
        if self._viewer is None:
            self._viewer = self.client()
        return dict(self._viewer.get("/api/status").json())

    def mockplc(self, *args: str) -> subprocess.CompletedProcess[str]:
        """Run `cell mockplc ARGS --control <this cell's mock>`."""
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "cell",
                "mockplc",
                *args,
                "--control",
                self.settings.mockplc_control,
            ],
            capture_output=True,
            text=True,
            timeout=20,
            check=False,
        )


def cell_run_command(settings: Settings) -> list[str]:
    """The command line of `cell run --sim` for these settings."""
    return [
        sys.executable,
        "-m",
        "cell",
        "run",
        "--sim",
        "--state-dir",
        settings.state_dir,
        "--web-port",
        str(settings.web_port),
        "--opcua-port",
        str(settings.opcua_port),
        "--plc-port",
        str(settings.plc_port),
        "--plc-protocol",
        settings.plc_protocol,
        "--mockplc-opcua-port",
        str(settings.mockplc_opcua_port),
        "--mockplc-can-port",
        str(settings.mockplc_can_port),
        "--mockplc-control",
        settings.mockplc_control,
        "--plc-data-age-ms",
        str(settings.plc_data_age_limit_ms),
        "--canopen-heartbeat-ms",
        str(settings.canopen_heartbeat_timeout_ms),
        "--canopen-data-age-ms",
        str(settings.canopen_data_age_limit_ms),
    ]


@contextlib.contextmanager
def start_cell(
    settings: Settings,
    log_path: Path,
    extra_args: Sequence[str] = (),
    env: Mapping[str, str] | None = None,
) -> Iterator[RunningCell]:
    """Start `cell run --sim` (with `extra_args`, e.g. `--config FILE`, and `env` added to the
    environment), wait until it is ready, and SIGTERM it on the way out."""
    with log_path.open("w") as log:
        process = subprocess.Popen(
            [*cell_run_command(settings), *extra_args],
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
            env={**os.environ, **env} if env else None,
        )
    cell = RunningCell(process, settings, log_path)
    try:
        wait_for(
            lambda: "cell ready" in log_path.read_text() or process.poll() is not None,
            timeout_s=60,
            what="cell ready",
        )
        assert process.poll() is None, "cell run exited:\n" + log_path.read_text()[-4000:]
        yield cell
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


@pytest.fixture
def running_cell(sim_settings: Settings, tmp_path: Path) -> Iterator[RunningCell]:
    """`cell run --sim` in a subprocess for one test (which may stop or kill it)."""
    with start_cell(sim_settings, tmp_path / "cell-run.log") as cell:
        yield cell


@pytest.fixture(scope="module")
def shared_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One `cell run --sim` for a whole test module; tests must leave it safe and running."""
    folder = tmp_path_factory.mktemp("cell")
    with start_cell(make_sim_settings(folder / "state"), folder / "cell-run.log") as cell:
        yield cell


@pytest.fixture
async def launcher(sim_settings: Settings) -> AsyncIterator[object]:
    """The launcher in this test's event loop (with the mock PLC), for holding capabilities."""
    import capnp

    from cell._launcher import Launcher

    async with capnp.kj_loop(), Launcher(sim_settings) as running:
        yield running


@pytest.fixture
def mock_plc(sim_settings: Settings) -> object:
    """The mock PLC that `launcher` started, through its control socket and Modbus."""
    from tests.mockplc_client import MockPlc

    return MockPlc(sim_settings.mockplc_control, "127.0.0.1", sim_settings.plc_port)
