"""What tests against a running `cell run --sim` do again and again: log in, run a job behind a
second person's approval, read the ledger and the mock PLC's own command journal."""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx

from cell.audit import ledger_paths, search
from tests.conftest import RunningCell, wait_for
from tests.mockplc_client import MockPlc

ROBOT_MODE = 20  # register: 2 idle, 3 running, 6 safety stop
CMD_SEQ = 103
IDLE, RUNNING = 2, 3


def mock_of(cell: RunningCell) -> MockPlc:
    """The cell's mock PLC, through its control socket and a plain Modbus client."""
    return MockPlc(cell.settings.mockplc_control, "127.0.0.1", cell.settings.plc_port)


def job_of(client: httpx.Client, job_id: str) -> dict[str, Any]:
    """GET /api/jobs/{id}."""
    response = client.get(f"/api/jobs/{job_id}")
    assert response.status_code == 200, response.text
    return dict(response.json())


def job_where(client: httpx.Client, job_id: str, state: str, substate: str | None = None) -> Any:
    """The job when it is in `state` (and `substate`), else None."""
    job = job_of(client, job_id)
    if job["state"] == state and (substate is None or job["substate"] == substate):
        return job
    return None


def pending_for(client: httpx.Client, job_id: str) -> Any:
    """The pending approval of a job, or None."""
    response = client.get("/api/approvals", params={"state": "pending"})
    assert response.status_code == 200, response.text
    mine = [a for a in response.json() if a["job_id"] == job_id]
    return mine[0] if mine else None


def ledger(cell: RunningCell) -> list[Any]:
    """Every ledger entry, newest first."""
    return search(ledger_paths(cell.settings.state_dir).db, limit=100_000)


def safe(cell: RunningCell) -> bool:
    """Whether the console reads the cell as safe."""
    safety = cell.status()["safety"]
    assert isinstance(safety, dict)
    return bool(safety["ok"])


def make_safe(cell: RunningCell) -> None:
    """Clear every fault, press the physical reset and wait for the console to read safe."""
    mock = mock_of(cell)
    mock.clear(everything=True)
    mock.request({"op": "inject", "kind": "safety-reset", "args": {}})
    wait_for(lambda: safe(cell), 15, what="the cell safe again")


@dataclass
class Operators:
    """The two operators of the four-eyes rule, logged in to the console."""

    op1: httpx.Client
    op2: httpx.Client

    @classmethod
    @contextlib.contextmanager
    def of(cls, cell: RunningCell) -> Iterator[Operators]:
        """op1 asks, op2 signs (and holds the control seat until the block ends)."""
        op1, op2 = cell.client("op1", "op1-sim"), cell.client("op2", "op2-sim")
        taken = op2.post("/api/seat/take")
        assert taken.status_code == 200, taken.text
        try:
            yield cls(op1, op2)
        finally:
            op2.post("/api/seat/release")
            for client in (op1, op2):
                client.delete("/api/session")
                client.close()

    def approve_pending(self, job_id: str) -> dict[str, Any]:
        """op2 signs the job's pending approval; returns it."""
        approval = wait_for(lambda: pending_for(self.op1, job_id), 15, what="a pending approval")
        signed = self.op2.post(
            f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"}
        )
        assert signed.status_code == 200, signed.text
        return dict(approval)

    def run_job(self, cell: RunningCell, job_id: str, program: int, runs: int) -> dict[str, Any]:
        """op1 creates and starts a job, op2 approves it; returns once the robot runs it."""
        created = self.op1.post(
            "/api/jobs",
            json={"id": job_id, "program": program, "runs_planned": runs, "start": True},
        )
        assert created.status_code == 201, created.text
        approval = self.approve_pending(job_id)
        wait_for(lambda: job_where(self.op1, job_id, "Running"), 15, what=f"{job_id} running")
        mock = mock_of(cell)
        wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == RUNNING, 10, what="robot running")
        return approval


def service_pid(cell: RunningCell, name: str) -> int:
    """The pid of one service of the cell, from the launcher's run file."""
    services = cell.run_info()["services"]
    assert isinstance(services, dict)
    return int(services[name]["pid"])


def signal_service(cell: RunningCell, name: str, signum: signal.Signals) -> None:
    """Send a signal to one service of the cell."""
    os.kill(service_pid(cell, name), signum)


def executed_since(mock: MockPlc, index: int) -> list[dict[str, Any]]:
    """The mock PLC's own journal of executed commands after entry `index`."""
    return [dict(entry) for entry in mock.journal(since=index)]


def journal_index(mock: MockPlc) -> int:
    """The index of the newest entry of the mock's journal (0 when none)."""
    answer = mock.request({"op": "journal", "since": 2**62})
    return int(answer["next"])
