"""Must-hold against a real `cell run --sim`: a job's runs and parts are the PLC's own counters,
summed over its program runs, across a safety trip and a resume, and the job ends at exactly its
planned runs. The evidence is the mock PLC's own journal (every START with the counters the run
before it ended with) and its registers, against what the console (and so the MES, which reads
the same job store) shows."""

from __future__ import annotations

import time
from typing import Any

import pytest

from tests.cell_flow import (
    IDLE,
    ROBOT_MODE,
    Operators,
    executed_since,
    job_of,
    job_where,
    journal_index,
    make_safe,
    mock_of,
)
from tests.conftest import RunningCell, wait_for

pytestmark = pytest.mark.timeout(300)

CYCLE_COUNT, PARTS_GOOD, PARTS_BAD = 27, 33, 34
RUNS_PLANNED = 12
TRIP_AFTER_CYCLES = 4


def _latched(operators: Operators, key: str) -> bool:
    alarms = operators.op1.get("/api/alarms").json()
    return any(a["key"] == key and a["latched"] for a in alarms)


def _starts(entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in entries if e["command_name"] == "START" and e["result"] == "OK"]


def test_a_jobs_counts_are_the_plcs_across_a_trip_and_a_resume(running_cell: RunningCell) -> None:
    cell = running_cell
    make_safe(cell)
    mock = mock_of(cell)
    before = journal_index(mock)
    with Operators.of(cell) as operators:
        operators.run_job(cell, "COUNT-1", program=1, runs=RUNS_PLANNED)
        wait_for(
            lambda: mock.registers(CYCLE_COUNT, 1)[0] >= TRIP_AFTER_CYCLES,
            30,
            what=f"{TRIP_AFTER_CYCLES} cycles",
        )
        mock.inject("estop")
        wait_for(
            lambda: job_where(operators.op1, "COUNT-1", "Interrupted", "Suspended"),
            10,
            what="the job suspended by the trip",
        )
        mock.clear("estop")
        mock.request({"op": "inject", "kind": "safety-reset", "args": {}})
        wait_for(lambda: cell.status()["safety"]["ok"], 15, what="the cell safe again")
        # The e-stop alarm stays latched until a person resets it; no start is approved before.
        reset = operators.op2.post("/api/alarms/safety.estop/reset", json={"comment": "checked"})
        assert reset.status_code == 200, reset.text
        wait_for(lambda: not _latched(operators, "safety.estop"), 10, what="the alarm reset")
        done_at_trip = job_of(operators.op1, "COUNT-1")["runs_completed"]

        # Resuming needs the control seat: op2 hands it to op1, and takes it back to sign.
        assert operators.op1.post("/api/seat/request").status_code == 200
        assert operators.op2.post("/api/seat/hand-over", json={"to": "op1"}).status_code == 200
        resumed = operators.op1.post("/api/jobs/COUNT-1/resume", json={"reason": "e-stop test"})
        assert resumed.status_code == 200, resumed.text
        assert operators.op1.post("/api/seat/release").status_code == 200
        assert operators.op2.post("/api/seat/take").status_code == 200
        approval = operators.approve_pending("COUNT-1")
        assert approval["action"] == "resume_after_trip"
        assert approval["runs"] == RUNS_PLANNED - done_at_trip  # exactly the runs left

        job = wait_for(
            lambda: job_where(operators.op1, "COUNT-1", "Ended"),
            RUNS_PLANNED * 3 + 30,
            what="the job ended",
        )
        ended_at = journal_index(mock)
        wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == IDLE, 10, what="the robot idle")
        # A count that came late, or a START that should not come, would show within this.
        time.sleep(2.0)
        job = job_of(operators.op1, "COUNT-1")

    entries = executed_since(mock, before)
    starts = _starts(entries)
    assert len(starts) == 2, entries  # the first run and the resumed one, nothing more
    cycles, good, bad = mock.registers(CYCLE_COUNT, 1)[0], *mock.registers(PARTS_GOOD, 2)
    for start in starts[1:]:  # each START after the first shows how the run before it ended
        counters = start["counters_before"]
        cycles += counters["cycle_count"]
        good += counters["parts_good"]
        bad += counters["parts_bad"]
    print(
        f"\nthe PLC ran {cycles} cycles ({good} good, {bad} bad) in {len(starts)} runs; "
        f"the job shows {job['runs_completed']} ({job['parts_good']}, {job['parts_bad']}), "
        f"{done_at_trip} of them before the trip"
    )
    assert starts[1]["counters_before"]["cycle_count"] == done_at_trip
    assert (job["runs_completed"], job["parts_good"], job["parts_bad"]) == (cycles, good, bad)
    assert job["runs_completed"] == RUNS_PLANNED
    assert (job["state"], job["result"]) == ("Ended", "successful")
    after_end = executed_since(mock, ended_at)
    assert not _starts(after_end), after_end
