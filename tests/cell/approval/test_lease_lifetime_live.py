"""The must-hold against a real `cell run --sim`: a cycle lease lives as long as its program's
cycles need, and time held does not count.

Program 6 (long-weld, 30 s cycles), 3 runs: the lease lives 3 x 30 s x 1.5 + 60 s = 195 s. The
job is paused in the middle of its second cycle for 60 s and resumed through the same lease, no
new approval, and ends Ended/successful with 3 runs. A lease that assumed 10 s cycles (90 s)
would have expired during the hold; one that counted the hold would have expired in the third
cycle (30 + 15 + 60 + 15 + 30 = 150 s of running, 210 s in all).
"""

from __future__ import annotations

import time
from datetime import datetime

import pytest

from tests.cell_flow import Operators, job_of, job_where, mock_of, pending_for, safe
from tests.conftest import RunningCell, wait_for

pytestmark = pytest.mark.timeout(400)

CYCLE_COUNT = 27  # mock PLC register
LONG_WELD, CYCLE_S, RUNS = 6, 30.0, 3
LIFETIME_S = RUNS * CYCLE_S * 1.5 + 60
HOLD_S = 60.0


def _seconds_until(iso: str) -> float:
    return datetime.fromisoformat(iso).timestamp() - time.time()


def test_a_long_cycle_job_held_for_a_minute_resumes_under_its_lease_and_ends(
    running_cell: RunningCell,
) -> None:
    cell = running_cell
    wait_for(lambda: safe(cell), 15, what="a safe cell")
    mock = mock_of(cell)
    with Operators.of(cell) as ops:
        approval = ops.run_job(cell, "LW-1", program=LONG_WELD, runs=RUNS)
        [lease] = ops.op1.get("/api/leases").json()
        assert (lease["program"], lease["cycles_allowed"]) == (LONG_WELD, RUNS)
        # Minted a few seconds ago at the approval, for 195 s.
        assert LIFETIME_S - 15 < _seconds_until(lease["expires_at"]) <= LIFETIME_S

        # The middle of the second cycle.
        wait_for(
            lambda: mock.registers(CYCLE_COUNT, 1)[0] >= 1, CYCLE_S + 15, what="the first cycle"
        )
        time.sleep(CYCLE_S / 2)
        assert mock.registers(CYCLE_COUNT, 1)[0] == 1
        paused = ops.op1.post("/api/jobs/LW-1/pause")
        assert paused.status_code == 200, paused.text
        wait_for(lambda: job_where(ops.op1, "LW-1", "Interrupted", "Held"), 10, what="LW-1 held")
        wait_for(lambda: cell.status()["cell"]["robot_mode"] == "held", 10, what="robot held")
        expires_before = _seconds_until(ops.op1.get("/api/leases").json()[0]["expires_at"])

        time.sleep(HOLD_S)
        # Held all along, the lease still in force and its time left untouched by the hold.
        assert job_where(ops.op1, "LW-1", "Interrupted", "Held")
        assert cell.status()["cell"]["robot_mode"] == "held"
        [still] = ops.op1.get("/api/leases").json()
        assert still["id"] == lease["id"]
        assert abs(_seconds_until(still["expires_at"]) - expires_before) < 3

        # op2 holds the control seat, which a resume needs; it goes through the held lease.
        resumed = ops.op2.post("/api/jobs/LW-1/resume")
        assert resumed.status_code == 200, resumed.text
        wait_for(lambda: job_where(ops.op1, "LW-1", "Running"), 10, what="LW-1 running again")
        assert pending_for(ops.op1, "LW-1") is None, "a resume of a held job needs no approval"

        deadline = time.monotonic() + 2 * CYCLE_S + 30
        job = job_of(ops.op1, "LW-1")
        while job["state"] not in {"Ended", "Aborted"} and time.monotonic() < deadline:
            time.sleep(0.1)
            job = job_of(ops.op1, "LW-1")
        assert (job["state"], job["result"]) == ("Ended", "successful"), job
        assert job["runs_completed"] == RUNS
        assert job["approval_id"] == approval["id"]
        assert mock.registers(CYCLE_COUNT, 1)[0] == RUNS
