"""Every consumer fails closed, against a real `cell run --sim` (issue: fail closed everywhere).

A PLC gateway that freezes (SIGSTOP) or whose push stream dies while it still answers reads as
SAFETY UNKNOWN in the console, the MES server and the alarms within the data-age limit plus a
poll, the lease in force dies, and everything recovers by itself. A robot started by hand at
the cell with no lease, or running on through a corrupt PLC image, is stopped, as the mock
PLC's own command journal shows. The evidence is read where the user would see it: HTTP, OPC
UA, the mock's journal and registers, the ledger.
"""

from __future__ import annotations

import asyncio
import dataclasses
import signal
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
from asyncua import ua

from tests.cell_flow import (
    IDLE,
    ROBOT_MODE,
    RUNNING,
    Operators,
    executed_since,
    job_of,
    job_where,
    journal_index,
    ledger,
    make_safe,
    mock_of,
    pending_for,
    signal_service,
)
from tests.conftest import RunningCell, make_sim_settings, start_cell, wait_for
from tests.gateways.mes.mes_support import VENDOR_URI, make_client

pytestmark = pytest.mark.timeout(300)
POLL_MS = 20
# What a loaded 2-core machine adds to a decision made on time (scheduling, the HTTP read).
SCHEDULING_SLACK_MS = 150


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One simulated cell with the gateway's test hook armed (SIGUSR1 pauses its pushes)."""
    folder: Path = tmp_path_factory.mktemp("fail-closed")
    settings = make_sim_settings(folder / "state")
    with start_cell(settings, folder / "cell-run.log", env={"CELL_TEST_HOOKS": "1"}) as running:
        yield running


def _safety(client: httpx.Client) -> dict[str, Any]:
    body = client.get("/api/status").json()
    return dict(body["safety"])


def _alarm(client: httpx.Client, key: str) -> dict[str, Any] | None:
    for alarm in client.get("/api/alarms").json():
        if alarm["key"] == key:
            return dict(alarm)
    return None


async def _mes_safety(cell: RunningCell) -> tuple[bool, list[str]]:
    """The vendor Safety variables as an MES client reads them (anonymous viewer in --sim)."""
    client = await make_client(cell, user=None)
    async with client:
        ns = (await client.get_namespace_array()).index(VENDOR_URI)
        base = f"{cell.settings.cell_name}.Supervisor.Safety"
        ok = await client.get_node(ua.NodeId(f"{base}.Ok", ns)).read_value()
        reasons = await client.get_node(ua.NodeId(f"{base}.Reasons", ns)).read_value()
        return bool(ok), list(reasons or [])


def _silent_ms(detail: str) -> int:
    # "nothing from gateways.plc for 512 ms"
    return int(detail.rsplit(" for ", 1)[1].split()[0])


def _everyone_reads_unknown(cell: RunningCell, viewer: httpx.Client, since_ns: int) -> None:
    """The console, the alarms and the MES server each read SAFETY UNKNOWN, decided on time."""
    limit_ms = cell.settings.plc_data_age_limit_ms
    safety = wait_for(
        lambda: (s := _safety(viewer))["unknown"] and s, 10, what="the console reads unknown"
    )
    assert safety["ok"] is False and safety["reasons"] == ["safety_stream_lost"]
    decided_ms = _silent_ms(safety["detail"])
    print(f"\nconsole: unknown after {decided_ms} ms of silence (limit {limit_ms} ms)")
    assert limit_ms <= decided_ms <= limit_ms + POLL_MS + SCHEDULING_SLACK_MS
    age_then = safety["age_ms"]
    time.sleep(0.2)
    assert _safety(viewer)["age_ms"] >= age_then + 150, "the age shown is the live age"
    alarm = wait_for(
        lambda: _alarm(viewer, "safety.safety_stream_lost"), 5, what="the stream-lost alarm"
    )
    assert alarm["state"] == "unack_active" and alarm["priority"] == "high"
    raised_ms = (datetime.fromisoformat(alarm["since"]).timestamp() * 1e9 - since_ns) / 1e6
    print(f"alarm raised {raised_ms:.0f} ms after the gateway went quiet")
    assert raised_ms <= limit_ms + POLL_MS + SCHEDULING_SLACK_MS
    ok, reasons = asyncio.run(_mes_safety(cell))
    assert not ok and reasons == ["No current safety state from the PLC gateway"], "MES too"


def _everyone_recovers(cell: RunningCell, viewer: httpx.Client) -> None:
    wait_for(lambda: _safety(viewer)["ok"], 10, what="the console safe again by itself")
    wait_for(
        lambda: (
            (a := _alarm(viewer, "safety.safety_stream_lost")) is None
            or a["state"] != "unack_active"
        ),
        5,
        what="the stream-lost alarm returned",
    )
    assert wait_for(lambda: asyncio.run(_mes_safety(cell))[0], 5, what="the MES reads ok again")


def _lease_died_of_unknown(cell: RunningCell, approval_id: str) -> dict[str, Any]:
    def died() -> Any:
        for record in ledger(cell):
            if record.action == "approval.lease_died" and record.approval_id == approval_id:
                return record
        return None

    record = wait_for(died, 10, what="the lease's death in the ledger")
    assert "safety_stream_lost" in record.parameters["reason"]
    return dict(record.parameters)


def test_a_frozen_plc_gateway_reads_as_unknown_everywhere_and_everything_recovers(
    cell: RunningCell,
) -> None:
    make_safe(cell)
    with Operators.of(cell) as operators:
        _frozen(cell, operators)


def _frozen(cell: RunningCell, operators: Operators) -> None:
    viewer = cell.client()
    approval = operators.run_job(cell, "FROZEN-1", program=5, runs=20)
    mock = mock_of(cell)
    before = journal_index(mock)
    frozen_at_ns = time.time_ns()
    signal_service(cell, "gateways.plc", signal.SIGSTOP)
    try:
        _everyone_reads_unknown(cell, viewer, frozen_at_ns)
        assert viewer.get("/api/leases").json() == [], "the lease in force died"
        # The frozen gateway writes no heartbeat: the PLC stops the cycle by itself.
        wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] != RUNNING, 5, what="robot stopped")
        sent = executed_since(mock, before)
        assert [e["command_name"] for e in sent] == [], "nothing reached the PLC while frozen"
    finally:
        signal_service(cell, "gateways.plc", signal.SIGCONT)
    _everyone_recovers(cell, viewer)
    _lease_died_of_unknown(cell, approval["id"])
    # What the supervisor asked for while the gateway was frozen was at most a stop.
    assert {e["command_name"] for e in executed_since(mock, before)} <= {"STOP"}
    job = wait_for(lambda: job_where(operators.op1, "FROZEN-1", "Interrupted"), 10, what="held")
    assert job["substate"] == "Suspended"
    assert operators.op1.post("/api/jobs/FROZEN-1/abort", json={}).status_code == 200


def test_a_push_stream_that_dies_while_the_gateway_answers_reads_as_unknown(
    cell: RunningCell,
) -> None:
    make_safe(cell)
    with Operators.of(cell) as operators:
        _quiet(cell, operators)


def _quiet(cell: RunningCell, operators: Operators) -> None:
    viewer = cell.client()
    approval = operators.run_job(cell, "QUIET-1", program=5, runs=20)
    mock = mock_of(cell)
    before = journal_index(mock)
    paused_at_ns = time.time_ns()
    signal_service(cell, "gateways.plc", signal.SIGUSR1)  # test hook: pushes stop, rest runs
    try:
        _everyone_reads_unknown(cell, viewer, paused_at_ns)
        # The gateway itself is alive: the lease's death brings a stop the PLC executes.
        wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == IDLE, 5, what="robot stopped")
        assert "STOP" in [e["command_name"] for e in executed_since(mock, before)]
        assert viewer.get("/api/leases").json() == []
    finally:
        signal_service(cell, "gateways.plc", signal.SIGUSR2)
    _everyone_recovers(cell, viewer)
    _lease_died_of_unknown(cell, approval["id"])
    assert operators.op1.post("/api/jobs/QUIET-1/abort", json={}).status_code == 200


def test_a_robot_started_by_hand_with_no_lease_is_stopped_and_ledgered(cell: RunningCell) -> None:
    make_safe(cell)
    mock = mock_of(cell)
    before = journal_index(mock)
    started = mock.request({"op": "inject", "kind": "local-start", "args": {"program": 1}})
    assert started["ok"], started
    wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == IDLE, 5, what="the robot stopped")
    sent = executed_since(mock, before)
    local, stop = sent[0], sent[1]
    assert (local["source"], local["command_name"]) == ("local", "START")
    assert (stop["source"], stop["command_name"], stop["result"]) == ("supervisor", "STOP", "OK")
    stopped_after_ms = (stop["monotonic_ns"] - local["monotonic_ns"]) / 1e6
    print(f"\nhand start stopped after {stopped_after_ms:.0f} ms")
    assert stopped_after_ms < 1000
    entry = wait_for(
        lambda: next(
            (r for r in ledger(cell) if r.action == "approval.unleased_motion_stop"), None
        ),
        5,
        what="the stop in the ledger",
    )
    assert entry.result == "accepted"
    assert "no cycle lease is alive" in entry.parameters["reason"]


@pytest.mark.parametrize("kind", ["inverse", "invalid", "version"])
def test_a_corrupt_image_mid_cycle_stops_the_robot_and_it_stays_stopped(
    cell: RunningCell, kind: str
) -> None:
    make_safe(cell)
    with Operators.of(cell) as operators:
        _corrupt(cell, operators, kind)


def _corrupt(cell: RunningCell, operators: Operators, kind: str) -> None:
    job_id = f"CORRUPT-{kind}"
    operators.run_job(cell, job_id, program=5, runs=20)
    mock = mock_of(cell)
    before = journal_index(mock)
    mock.inject("corrupt-image", variant=kind)
    injected = time.monotonic_ns()
    # The mock's own safety is fine, so only the supervisor can stop this robot.
    wait_for(lambda: executed_since(mock, before), 5, what="a command at the PLC")
    stop = executed_since(mock, before)[0]
    assert (stop["command_name"], stop["result"]) == ("STOP", "OK")
    stopped_ms = (stop["monotonic_ns"] - injected) / 1e6
    print(f"\ncorrupt-image {kind}: stopped {stopped_ms:.0f} ms after the injection")
    assert stopped_ms < 1000
    assert mock.registers(ROBOT_MODE, 1)[0] == IDLE
    mock.clear("corrupt-image")
    time.sleep(1.5)  # the image is good again: nothing may start it without a fresh approval
    assert mock.registers(ROBOT_MODE, 1)[0] == IDLE
    # The lease's stop, and perhaps the no-lease guard's for the unreadable status: stops only.
    assert {e["command_name"] for e in executed_since(mock, before)} == {"STOP"}
    assert operators.op1.post(f"/api/jobs/{job_id}/abort", json={}).status_code == 200


def test_a_latched_alarm_not_yet_reset_refuses_the_signature_naming_it(
    cell: RunningCell,
) -> None:
    make_safe(cell)
    with Operators.of(cell) as operators:
        _latched(cell, operators)


def _latched(cell: RunningCell, operators: Operators) -> None:
    mock = mock_of(cell)
    created = operators.op1.post(
        "/api/jobs", json={"id": "LATCH-1", "program": 1, "runs_planned": 2, "start": True}
    )
    assert created.status_code == 201, created.text
    approval = wait_for(lambda: pending_for(operators.op1, "LATCH-1"), 15, what="pending")
    # E-stop, released, physically reset at the cell: the PLC is safe again ...
    mock.inject("estop")
    wait_for(lambda: _alarm(operators.op2, "safety.estop"), 5, what="the e-stop alarm")
    mock.clear("estop")
    mock.request({"op": "inject", "kind": "safety-reset", "args": {}})
    wait_for(lambda: _safety(operators.op2)["ok"], 10, what="the PLC safe again")
    # ... but nobody has reset the latched alarm in the console.
    alarm = _alarm(operators.op2, "safety.estop")
    assert alarm is not None and alarm["latched"]
    before = journal_index(mock)
    refused = operators.op2.post(
        f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"}
    )
    assert refused.status_code in (403, 409), refused.text
    assert "Emergency stop pressed (safety.estop)" in refused.json()["error"]
    assert executed_since(mock, before) == [], "nothing reached the PLC"
    reset = operators.op2.post("/api/alarms/safety.estop/reset", json={"comment": "inspected"})
    assert reset.status_code == 200, reset.text
    wait_for(
        lambda: not ((a := _alarm(operators.op2, "safety.estop")) and a["latched"]),
        5,
        what="the latch reset",
    )
    signed = wait_for(
        lambda: (
            (
                r := operators.op2.post(
                    f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"}
                )
            ).status_code
            == 200
            and r
        ),
        5,
        what="the signature accepted once the alarm is reset",
    )
    assert signed.json()["state"] == "approved"
    wait_for(
        lambda: job_where(operators.op1, "LATCH-1", "Ended"),
        30,
        what=f"the job ended ({job_of(operators.op1, 'LATCH-1')['history'][-3:]})",
    )


@pytest.fixture
def strict_cell(tmp_path: Path) -> Iterator[RunningCell]:
    """A cell at the production data-age limit of 200 ms (the other test cells run at 500)."""
    settings = dataclasses.replace(make_sim_settings(tmp_path / "state"), plc_data_age_limit_ms=200)
    with start_cell(settings, tmp_path / "cell-run.log") as running:
        yield running


def test_a_slow_plc_gets_the_stop_at_once_not_after_the_link_times_out(
    strict_cell: RunningCell,
) -> None:
    cell = strict_cell
    wait_for(lambda: _safety(cell.client())["ok"], 15, what="safe")
    with Operators.of(cell) as operators:
        operators.run_job(cell, "SLOW-1", program=5, runs=20)
        mock = mock_of(cell)
        before = journal_index(mock)
        injected = time.monotonic_ns()
        # Every answer 250 ms late: the data is stale, yet the link (0.3 s timeout) stays up.
        mock.inject("latency", latency_ms=250)
        try:
            wait_for(lambda: executed_since(mock, before), 5, what="a stop at the PLC")
            stop = executed_since(mock, before)[0]
            assert (stop["command_name"], stop["result"]) == ("STOP", "OK")
            reached_ms = (stop["monotonic_ns"] - injected) / 1e6
            print(
                f"\nlatency 250 ms, limit 200 ms: the stop reached the PLC in {reached_ms:.0f} ms"
            )
            assert reached_ms < 500
        finally:
            mock.clear("latency")
        wait_for(lambda: _safety(operators.op1)["ok"], 15, what="safe again")
        assert operators.op1.post("/api/jobs/SLOW-1/abort", json={}).status_code == 200
