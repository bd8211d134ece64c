"""Drive alarms end to end: a simulated drive's fault on the mock's CAN bus -> gateways.canopen
-> alarms -> the operator's HTTP API, with the latency the alarm journal shows."""

from __future__ import annotations

import dataclasses
import datetime as dt
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import RunningCell, make_sim_settings, start_cell, wait_for
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(120)
HEARTBEAT_TIMEOUT_MS = 600


@pytest.fixture(scope="module")
def drive_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One `cell run --sim` with its simulated drives, for the module."""
    folder = tmp_path_factory.mktemp("drives")
    # Two cores shared with other test cells stall a process now and then for a few hundred
    # ms; the shipped 300 ms would turn those into real heartbeat losses before the test.
    settings = dataclasses.replace(
        make_sim_settings(folder / "state"), canopen_heartbeat_timeout_ms=HEARTBEAT_TIMEOUT_MS
    )
    config = folder / "cell.toml"
    config.write_text(f"[canopen]\nheartbeat_timeout_ms = {HEARTBEAT_TIMEOUT_MS}\n")
    with start_cell(settings, folder / "cell-run.log", ["--config", str(config)]) as cell:
        yield cell


def _alarms(client: httpx.Client) -> dict[str, dict[str, Any]]:
    response = client.get("/api/alarms")
    assert response.status_code == 200, response.text
    return {alarm["key"]: alarm for alarm in response.json()}


def _journal(client: httpx.Client, key: str) -> list[dict[str, Any]]:
    response = client.get("/api/alarms/journal", params={"key": key})
    assert response.status_code == 200, response.text
    return list(response.json())


def _mock(cell: RunningCell) -> MockPlc:
    return MockPlc(cell.settings.mockplc_control, "127.0.0.1", cell.settings.plc_port)


def _drives_up(cell: RunningCell, op: httpx.Client) -> None:
    # Up once the gateway hears both drives: no drive alarm active. A heartbeat loss latched
    # by a stall at start (a loaded machine) is reset once the drive is heard again.
    time.sleep(6.0)  # past the missing alarm's on-delay at boot

    def quiet() -> bool:
        alarms = _alarms(op)
        for key, alarm in alarms.items():
            if key.endswith(".heartbeat") and alarm["latched"]:
                _reset(op, key)
        alarms = _alarms(op)
        active = ("unack_active", "ack_active")
        return not any(k.startswith("drive.") and a["state"] in active for k, a in alarms.items())

    wait_for(quiet, 15, interval_s=0.2, what="no drive alarm active")


def _reset(op: httpx.Client, key: str) -> httpx.Response:
    assert op.post("/api/seat/take").status_code == 200
    try:
        answer = op.post(f"/api/alarms/{key}/reset", json={"comment": "drive heard again"})
        op.post(f"/api/alarms/{key}/ack", json={})
        return answer
    finally:
        op.post("/api/seat/release")


def test_an_emcy_reaches_the_operator_with_its_code_in_words(drive_cell: RunningCell) -> None:
    op = drive_cell.client("op1", "op1-sim")
    _drives_up(drive_cell, op)
    _mock(drive_cell).inject("drive-emcy", drive="gripper", code=0x2310)
    alarm = wait_for(
        lambda: _alarms(op).get("drive.gripper.emcy"), 5, interval_s=0.05, what="EMCY alarm"
    )
    assert alarm["state"] == "unack_active"
    assert "0x2310" in alarm["text"] and "Continuous over-current" in alarm["text"]
    assert alarm["priority"] == "high"
    assert alarm["text"].startswith("Gripper drive EMCY")
    # The drive faulted with it: its fault alarm follows, not first-out of the cascade.
    fault = wait_for(
        lambda: _alarms(op).get("drive.gripper.fault"), 5, interval_s=0.05, what="fault alarm"
    )
    assert "0x2310" in fault["text"]
    alarms = _alarms(op)
    flags = [alarms[k]["first_out"] for k in ("drive.gripper.emcy", "drive.gripper.fault")]
    assert flags.count(True) == 1, alarms


def test_a_heartbeat_loss_is_alarmed_within_the_timeout_and_100_ms(
    drive_cell: RunningCell,
) -> None:
    op = drive_cell.client("op1", "op1-sim")
    timeout_ms = drive_cell.settings.canopen_heartbeat_timeout_ms
    before = len(_journal(op, "drive.conveyor.heartbeat"))
    injected_ns = time.time_ns()
    _mock(drive_cell).inject("drive-heartbeat-loss", drive="conveyor")
    answered_ns = time.time_ns()
    alarm = wait_for(
        lambda: _alarms(op).get("drive.conveyor.heartbeat"), 5, interval_s=0.05, what="heartbeat"
    )
    assert alarm["latched"] and alarm["priority"] == "high"
    assert "CAN cable and power" in alarm["action"]
    rows = _journal(op, "drive.conveyor.heartbeat")[before:]
    activated = next(r["at"] for r in rows if r["event"] == "activate")
    activated_ns = int(
        dt.datetime.fromisoformat(activated.replace("Z", "+00:00")).timestamp() * 1e9
    )
    latency_ms = (activated_ns - injected_ns) / 1e6
    print(f"\nheartbeat loss to alarm: {latency_ms:.0f} ms (timeout {timeout_ms} ms)")
    assert latency_ms <= timeout_ms + 100
    # Not before the heartbeat can have gone stale: the last one came at most a period earlier.
    assert (activated_ns - answered_ns) / 1e6 >= timeout_ms - 150
    # Heard again: the latch holds until a person resets the alarm, which is now allowed.
    _mock(drive_cell).request({"op": "clear", "kind": "drive-heartbeat-loss"})

    assert op.post("/api/seat/take").status_code == 200
    try:

        def reset() -> dict[str, Any] | None:
            answer = op.post(
                "/api/alarms/drive.conveyor.heartbeat/reset", json={"comment": "cable reseated"}
            )
            return dict(answer.json()) if answer.status_code == 200 else None

        done = wait_for(reset, 5, interval_s=0.2, what="the reset once the drive is heard again")
    finally:
        op.post("/api/seat/release")
    assert done["alarm"]["state"] == "returned_unack"


def test_no_service_logged_a_traceback_through_all_of_it(drive_cell: RunningCell) -> None:
    assert Path(drive_cell.log_path).read_text().count("Traceback") == 0
