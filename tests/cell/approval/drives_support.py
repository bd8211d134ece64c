"""What the live drive tests do again and again against a `cell run --sim`: start a cell whose
drives are healthy, read the drives (the console's board and the mock's own), ask for a drive
action through the console and sign it."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from tests.cell_flow import Operators
from tests.conftest import RunningCell, make_sim_settings, start_cell, wait_for
from tests.mockplc_client import MockPlc

CONTROLWORD = 0x6040
FAULT_RESET_BIT = 0x0080
NODES = {"conveyor": 2, "gripper": 3}


@contextlib.contextmanager
def drive_cell(folder: Path) -> Iterator[RunningCell]:
    """One simulated cell, its mock's CAN bus on a free port of its own, safe and with both
    drives healthy."""
    # make_sim_settings gives the drives a heartbeat timeout loaded cores do not trip by
    # themselves: a loss latched by a stall would hold the cell (drives hold it) until a reset.
    settings = make_sim_settings(folder / "state")
    with start_cell(settings, folder / "cell-run.log") as c:
        wait_for(lambda: c.status()["safety"]["ok"], 30, what="a safe cell")
        wait_for(lambda: all_healthy(c), 30, what="both drives healthy")
        yield c


def drives(cell: RunningCell) -> dict[str, dict[str, Any]]:
    """`GET /api/drives` as the sim viewer, by drive name."""
    answer = cell.client().get("/api/drives").json()
    return {drive["name"]: drive for drive in answer["drives"]}


def all_healthy(cell: RunningCell) -> bool:
    """Whether the console shows every drive healthy."""
    return all(drive["healthy"] for drive in drives(cell).values())


def controlwords(mock: MockPlc, since: int, drive: str) -> list[int]:
    """The controlwords the drive received after entry `since`: by RPDO or by SDO download."""
    words = []
    for entry in mock.can_journal(since):
        if entry["node"] != NODES[drive] or entry["dropped"]:
            continue
        if entry["kind"] == "rpdo" and entry.get("controlword") is not None:
            words.append(int(entry["controlword"]))  # type: ignore[call-overload]
        elif entry["kind"] == "sdo" and entry.get("write") and entry["od_index"] == CONTROLWORD:
            words.append(int(entry["value"]))  # type: ignore[call-overload]
    return words


def state_of(mock: MockPlc, drive: str) -> str:
    """The drive's CiA 402 state as the mock's drive itself has it, lower case."""
    return str(mock.drives()[drive]["state"]).lower()


def ask(client: httpx.Client, drive: str, what: str) -> str:
    """Ask for a drive action; a refusal because safety was not ok for a moment (a PLC read
    failing on these loaded cores) is asked again once safe, as a person would."""
    for _ in range(3):
        wait_for(lambda: safe(client), 15, what="a safe cell")
        asked = client.post(f"/api/drives/{drive}/{what}")
        if asked.status_code == 202:
            return str(asked.json()["approval_id"])
        assert "safety is not ok" in asked.text, asked.text
    raise AssertionError("refused three times: the cell was not safe")


def safe(client: httpx.Client) -> bool:
    """Whether the console reads the cell as safe."""
    return bool(client.get("/api/status").json()["safety"]["ok"])


def approval(client: httpx.Client, approval_id: str) -> dict[str, Any]:
    """`GET /api/approvals/{id}`."""
    response = client.get(f"/api/approvals/{approval_id}")
    assert response.status_code == 200, response.text
    return dict(response.json())


def sign(client: httpx.Client, approval_id: str, password: str) -> httpx.Response:
    """Approve as the client's person."""
    return client.post(f"/api/approvals/{approval_id}/approve", json={"password": password})


def sign_when_safe(cell: RunningCell, client: httpx.Client, approval_id: str) -> None:
    """op2 signs; a PLC read that fails on these loaded cores makes safety not ok for a moment,
    and the approval service then rightly refuses: sign again once safe, as a person would."""
    for _ in range(3):
        wait_for(lambda: safe(client), 15, what="a safe cell")
        signed = sign(client, approval_id, "op2-sim")
        if signed.status_code == 200:
            return
        assert "safety is not ok" in signed.text, signed.text
    raise AssertionError("refused three times: the cell was not safe")


def fault_reset(cell: RunningCell, operators: Operators, drive: str) -> None:
    """op1 asks for a fault reset of `drive`, op2 approves; until the drive is healthy. Then op2
    (holding the control seat) resets the drive's latched alarms, as a person would: they hold
    the cell too."""
    approval_id = ask(operators.op1, drive, "fault-reset")
    sign_when_safe(cell, operators.op2, approval_id)
    wait_for(lambda: drives(cell)[drive]["healthy"], 10, what=f"{drive} healthy again")
    reset_latched_alarms(operators.op2, f"drive.{drive}.")


def latched_alarms(client: httpx.Client, prefix: str) -> list[str]:
    """The keys of the latched alarms not yet reset whose key starts with `prefix`."""
    alarms = client.get("/api/alarms").json()
    return [a["key"] for a in alarms if a["key"].startswith(prefix) and a["latched"]]


def reset_latched_alarms(client: httpx.Client, prefix: str) -> None:
    """Reset (and acknowledge) every latched alarm of `prefix`; the client holds the seat."""
    for key in latched_alarms(client, prefix):

        def reset(key: str = key) -> bool:
            answer = client.post(f"/api/alarms/{key}/reset", json={"comment": "drive back"})
            return answer.status_code == 200

        wait_for(reset, 10, interval_s=0.2, what=f"{key} reset")
        client.post(f"/api/alarms/{key}/ack", json={})
    wait_for(lambda: not latched_alarms(client, prefix), 10, what=f"no latched {prefix} alarm")
