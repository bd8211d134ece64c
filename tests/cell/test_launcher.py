"""The service graph on a simulated cell, as a user of `cell run --sim` sees it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cell import Settings
from cell._authority import AUTHORITY
from cell.audit import ledger_paths, search, verify
from tests.conftest import ROOT, RunningCell, start_cell, wait_for

pytestmark = pytest.mark.timeout(180)


def _tcp_peers(pid: int) -> set[tuple[str, int]]:
    """The remote (host, port) of every TCP socket the process holds, from /proc."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    peers = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes and fields[3] == "01":  # 01: ESTABLISHED
                host_hex, port_hex = fields[2].rsplit(":", 1)
                peers.add((host_hex, int(port_hex, 16)))
    return peers


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


def _status_where(cell: RunningCell, condition: Callable[[dict[str, Any]], bool]) -> Any:
    status = cell.status()
    return status if condition(status) else None


def test_status_page_follows_an_injected_estop_and_the_reset(running_cell: RunningCell) -> None:
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="safety ok at start")
    assert running_cell.mockplc("inject", "estop").returncode == 0
    # How fast is measured where load cannot fake it: the e-stop drill's reaction time (limit
    # 1 s) and bench/. Timed here, it included the CLI's own start-up and failed under load.
    status = wait_for(
        lambda: _status_where(running_cell, lambda s: not s["safety"]["ok"]), 5, what="unsafe"
    )
    assert "estop" in status["safety"]["reasons"]
    assert status["safety"]["stop_cause"] == "estop"

    assert running_cell.mockplc("clear", "estop").returncode == 0
    status = wait_for(
        lambda: _status_where(running_cell, lambda s: "estop" not in s["safety"]["reasons"]),
        5,
        what="estop reason gone",
    )
    # The e-stop is released but the safety circuit stays latched until the physical reset.
    assert not status["safety"]["ok"]
    assert "safety_reset_required" in status["safety"]["reasons"]
    assert running_cell.mockplc("inject", "safety-reset").returncode == 0
    wait_for(lambda: running_cell.status()["safety"]["ok"], 5, what="safe after reset")


def test_only_the_plc_gateway_has_a_socket_to_the_plc(running_cell: RunningCell) -> None:
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="safety ok")
    services = running_cell.run_info()["services"]
    plc_port = running_cell.settings.plc_port
    holders = {
        name
        for name, info in services.items()
        if any(port == plc_port for _, port in _tcp_peers(info["pid"]))
    }
    assert holders == {"gateways.plc"}
    launcher_pid = running_cell.process.pid
    assert not any(port == plc_port for _, port in _tcp_peers(launcher_pid))


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_stops_everything_within_five_seconds(
    running_cell: RunningCell, signum: signal.Signals
) -> None:
    info = running_cell.run_info()
    pids = [s["pid"] for s in info["services"].values()] + [info["mockplc_pid"]]
    assert all(_alive(pid) for pid in pids)
    started = time.monotonic()
    running_cell.process.send_signal(signum)
    running_cell.process.wait(timeout=10)
    assert time.monotonic() - started < 5.0
    assert running_cell.process.returncode == 0
    wait_for(lambda: not any(_alive(pid) for pid in pids), 2, what="no process left")
    # The ledger of the run verifies and records each start and the stop.
    paths = ledger_paths(running_cell.settings.state_dir)
    assert verify(paths.db, paths.key).ok
    actions = [r.action for r in search(paths.db, limit=1000)]
    assert actions.count("service.start") == len(AUTHORITY)
    # Every service but the ledger, which closes last.
    assert actions.count("service.stop") == len(AUTHORITY) - 1
    assert actions[-1] == "launcher.stop"


def test_sigkill_of_the_launcher_leaves_no_process(running_cell: RunningCell) -> None:
    info = running_cell.run_info()
    pids = [s["pid"] for s in info["services"].values()] + [info["mockplc_pid"]]
    running_cell.process.send_signal(signal.SIGKILL)
    running_cell.process.wait(timeout=10)
    wait_for(lambda: not any(_alive(pid) for pid in pids), 5, what="no process left")
    # The next start on the same state folder records that the last one never stopped cleanly.
    settings = running_cell.settings
    with start_cell(settings, Path(settings.state_dir).parent / "again.log"):
        paths = ledger_paths(settings.state_dir)
        entry = wait_for(
            lambda: next(
                (r for r in search(paths.db, limit=1000) if r.action == "launcher.unclean_stop"),
                None,
            ),
            10,
            what="the unclean stop in the ledger",
        )
        assert entry.parameters["previous_launcher_pid"] == info["launcher_pid"]
        assert "jobs" in entry.parameters["services"]


def test_audit_verify_cli_names_the_first_edited_entry(running_cell: RunningCell) -> None:
    running_cell.process.send_signal(signal.SIGTERM)
    running_cell.process.wait(timeout=10)
    state = running_cell.settings.state_dir
    ok = subprocess.run(
        [sys.executable, "-m", "cell", "audit", "verify", "--state-dir", state],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=False,
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    import sqlite3

    paths = ledger_paths(state)
    with sqlite3.connect(paths.db) as db:
        # As an attacker with file access would: the append-only triggers go first.
        db.execute("DROP TRIGGER IF EXISTS ledger_no_update")
        db.execute("UPDATE ledger SET person = 'mallory' WHERE seq = 3")
    bad = subprocess.run(
        [sys.executable, "-m", "cell", "audit", "verify", "--state-dir", state],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=False,
    )
    assert bad.returncode == 1
    assert "entry 3" in bad.stdout + bad.stderr
    assert "Traceback" not in bad.stdout + bad.stderr


def test_a_busy_plc_port_is_a_clear_error(sim_settings: Settings, tmp_path: Path) -> None:
    import socket

    from tests.conftest import cell_run_command

    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", sim_settings.plc_port))
        squatter.listen()
        result = subprocess.run(
            cell_run_command(sim_settings), capture_output=True, text=True, timeout=60, cwd=ROOT
        )
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert "mock PLC" in result.stderr
