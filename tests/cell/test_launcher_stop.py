"""SIGTERM stops a real `cell run --sim` within 10 s whatever its children do.

A child that does not stop on SIGTERM is here one that is stopped (SIGSTOP): it cannot run a
handler, as a service stuck in a write or a busy loop cannot, and only SIGKILL ends it. The
launcher SIGKILLs it past its grace (or every process left past the bound, or at a second
signal), says which it killed, and exits with status 3 (EXIT_KILLED) instead of 0.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cell._launcher import STOP_BOUND_S, STOP_GRACEFUL_S
from cell._launcher_run import EXIT_KILLED
from tests.conftest import RunningCell, make_sim_settings, start_cell, wait_for

pytestmark = pytest.mark.timeout(180)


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
