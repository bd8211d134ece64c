"""SIGTERM stops a real `cell run --sim` within 10 s whatever its children do.

A child that does not stop on SIGTERM is here one that is stopped (SIGSTOP): it cannot run a
handler, as a service stuck in a write or a busy loop cannot, and only SIGKILL ends it. The
launcher SIGKILLs it past its grace (or every process left past the bound, or at a second
signal), says which it killed, and exits with status 3 (EXIT_KILLED) instead of 0.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from cell._launcher import STOP_BOUND_S, STOP_GRACEFUL_S
from cell._launcher_run import EXIT_KILLED
from tests.conftest import (
    ROOT,
    RunningCell,
    cell_run_command,
    make_sim_settings,
    start_cell,
    wait_for,
)

pytestmark = pytest.mark.timeout(180)
F_SETPIPE_SZ = 1031  # Linux: a pipe's capacity


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[RunningCell]:
    """A sim cell for one test, which stops it."""
    with start_cell(make_sim_settings(tmp_path / "state"), tmp_path / "cell-run.log") as running:
        yield running


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


def _children(cell: RunningCell) -> dict[str, int]:
    """Every process of the cell by name: the services and the mock PLC."""
    info = cell.run_info()
    services = info["services"]
    assert isinstance(services, dict)
    pids = {name: int(entry["pid"]) for name, entry in services.items()}
    pids["mockplc"] = int(str(info["mockplc_pid"]))
    return pids


def _stopped_within_the_bound(cell: RunningCell, started: float) -> float:
    cell.process.wait(timeout=STOP_BOUND_S + 5)
    elapsed = time.monotonic() - started
    assert elapsed < STOP_BOUND_S, f"the cell took {elapsed:.1f} s to stop"
    return elapsed


def test_a_child_that_ignores_sigterm_is_sigkilled_and_the_exit_status_says_so(
    cell: RunningCell,
) -> None:
    pids = _children(cell)
    os.kill(pids["gateways.mes"], signal.SIGSTOP)
    started = time.monotonic()
    cell.process.send_signal(signal.SIGTERM)
    _stopped_within_the_bound(cell, started)
    assert cell.process.returncode == EXIT_KILLED
    wait_for(lambda: not any(_alive(p) for p in pids.values()), 2, what="no process left")
    said = cell.log_path.read_text()
    assert f"SIGKILLed gateways.mes (pid {pids['gateways.mes']})" in said
    assert f"exit status {EXIT_KILLED}" in said
    # Only the stuck one was killed: the others stopped on their SIGTERM.
    assert "SIGKILLed web" not in said and "SIGKILLed cell.audit" not in said


def test_when_every_child_ignores_sigterm_all_are_sigkilled_within_the_bound(
    cell: RunningCell,
) -> None:
    pids = _children(cell)
    for pid in pids.values():
        os.kill(pid, signal.SIGSTOP)
    started = time.monotonic()
    cell.process.send_signal(signal.SIGTERM)
    _stopped_within_the_bound(cell, started)
    assert cell.process.returncode == EXIT_KILLED
    wait_for(lambda: not any(_alive(p) for p in pids.values()), 2, what="no process left")
    said = cell.log_path.read_text()
    for name, pid in pids.items():
        assert f"{name} (pid {pid})" in said, f"{name} is not named as killed"


def test_a_second_signal_kills_at_once(cell: RunningCell) -> None:
    pids = _children(cell)
    for pid in pids.values():
        os.kill(pid, signal.SIGSTOP)
    started = time.monotonic()
    cell.process.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    cell.process.send_signal(signal.SIGINT)
    elapsed = _stopped_within_the_bound(cell, started)
    # Without the second signal the graceful stop would have run its full 7 s (each stuck
    # child has 4 s), then the SIGKILLs.
    assert elapsed < STOP_GRACEFUL_S - 1, f"{elapsed:.1f} s"
    assert cell.process.returncode == EXIT_KILLED
    wait_for(lambda: not any(_alive(p) for p in pids.values()), 2, what="no process left")
    assert "a second signal" in cell.log_path.read_text()


def _descendants(pid: int) -> set[int]:
    """Every process below `pid`, from /proc."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def test_a_signal_during_the_start_stops_what_was_started(tmp_path: Path) -> None:
    settings = make_sim_settings(tmp_path / "state")
    with (tmp_path / "cell-run.log").open("w") as log:
        launcher = subprocess.Popen(
            cell_run_command(settings), stdout=log, stderr=subprocess.STDOUT, cwd=ROOT
        )
    try:
        children = wait_for(lambda: _descendants(launcher.pid), 30, what="the first children")
        started = time.monotonic()
        launcher.send_signal(signal.SIGTERM)
        launcher.wait(timeout=STOP_BOUND_S + 5)
        assert time.monotonic() - started < STOP_BOUND_S
        assert launcher.returncode in (0, EXIT_KILLED)
        wait_for(lambda: not any(_alive(p) for p in children), 2, what="no process left")
        assert "cell ready" not in (tmp_path / "cell-run.log").read_text()
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()


def test_a_launcher_whose_stdout_nobody_reads_still_starts_serves_and_stops(tmp_path: Path) -> None:
    # Its standard output is a pipe of one page that nobody reads: the start-up's log lines
    # alone are more than it holds, and a launcher that wrote them itself would hang there.
    settings = make_sim_settings(tmp_path / "state")
    said = tmp_path / "stderr.log"
    read_end, write_end = os.pipe()
    fcntl.fcntl(write_end, F_SETPIPE_SZ, 4096)
    with said.open("w") as stderr:
        launcher = subprocess.Popen(
            cell_run_command(settings), stdout=write_end, stderr=stderr, cwd=ROOT
        )
    os.close(write_end)
    try:
        wait_for(lambda: "cell ready" in said.read_text() or launcher.poll() is not None, 60)
        assert launcher.poll() is None, said.read_text()[-2000:]
        with httpx.Client(base_url=f"http://127.0.0.1:{settings.web_port}", timeout=5) as web:
            answer = web.post("/api/session", json={"username": "viewer", "password": "viewer-sim"})
            assert answer.status_code == 200, answer.text
        # The lines waited in the launcher's queue (4 MiB; beyond, they are dropped and
        # counted: tests/cell/test_logwriter.py); once someone reads, they come.
        os.set_blocking(read_end, False)
        wait_for(lambda: _read_until(read_end, '"msg": "console listening"'), 10, what="the log")
        started = time.monotonic()
        launcher.send_signal(signal.SIGTERM)
        launcher.wait(timeout=STOP_BOUND_S + 5)
        assert time.monotonic() - started < STOP_BOUND_S
        assert launcher.returncode == 0
    finally:
        os.close(read_end)
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    # Each service's own log file has all of its lines.
    web_log = (Path(settings.state_dir) / "logs" / "web.jsonl").read_text()
    assert '"msg": "console listening"' in web_log


_echoed: list[str] = []


def _read_until(fd: int, needle: str) -> str | None:
    with contextlib.suppress(BlockingIOError):
        _echoed.append(os.read(fd, 1 << 16).decode(errors="replace"))
    text = "".join(_echoed)
    return text if needle in text else None
