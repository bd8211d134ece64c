"""The shared cell back to a clean state between drills: no fault, safe, every service up, the
robot idle, every drive healthy, no job of the drill left running, no pending approval, no
latched alarm."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from urllib.parse import quote

from drills._actions import COMMENT, seat
from drills._cellproc import CellHandle
from drills._observe import Recorder
from drills._observe_console import ConsoleError, Sessions
from drills._observe_mock import MockControl, MockError

log = logging.getLogger(__name__)

RESTORE_TIMEOUT_S = 30.0
SUPERVISOR = "sup1"
# Who asks for a drive's fault reset in a restore; the supervisor signs it (four eyes).
DRIVE_REQUESTER = "op1"
IDLE = 2
_OPEN_STATES = ("NotAllowedToStart", "AllowedToStart", "Running", "Interrupted")


@dataclass(frozen=True, slots=True)
class Restored:
    """Whether the cell is clean again, how long that took, and what is still wrong."""

    ok: bool
    took_ms: float
    problem: str = ""


async def restore(
    cell: CellHandle,
    sessions: Sessions,
    mock: MockControl,
    recorder: Recorder,
    job_ids: Iterable[str],
    timeout_s: float = RESTORE_TIMEOUT_S,
) -> Restored:
    """Undo what a drill left behind; `ok` False when the cell is not clean within the time."""
    loop = asyncio.get_running_loop()
    started = loop.time()
    deadline = started + timeout_s
    problem = ""
    while True:
        try:
            problem = await _restore(cell, sessions, mock, recorder, list(job_ids), deadline)
            break
        except (ConsoleError, MockError) as err:
            # A service the drill killed answers 503 until the launcher has it back: again.
            problem = str(err)
            if loop.time() > deadline:
                break
            await asyncio.sleep(0.2)
    took_ms = round((loop.time() - started) * 1000, 1)
    if problem:
        log.warning("cell not restored: %s", problem)
    return Restored(not problem, took_ms, problem)


def _problems(
    recorder: Recorder,
    cell: CellHandle,
    pending: list[str],
    alarms: list[str],
    drives: list[str],
) -> list[str]:
    problems = []
    status = recorder.last("status") or {}
    if not (status.get("safety") or {}).get("ok"):
        problems.append("the console does not read the cell safe")
    mock = recorder.last("mock") or {}
    if mock.get("ROBOT_MODE") != IDLE:
        problems.append(f"ROBOT_MODE {mock.get('ROBOT_MODE')}, not idle")
    down = [name for name, s in cell.services().items() if not s.get("up")]
    if down:
        problems.append("services not up: " + ", ".join(down))
    if pending:
        problems.append("approvals pending: " + ", ".join(pending))
    if alarms:
        problems.append("alarms latched: " + ", ".join(alarms))
    if drives:
        problems.append("drives not healthy: " + "; ".join(drives))
    return problems


async def _restore(
    cell: CellHandle,
    sessions: Sessions,
    mock: MockControl,
    recorder: Recorder,
    jobs: list[str],
    deadline: float,
) -> str:
    # A deadline checked in the loop, not a cancellation: every call below has its own timeout.
    loop = asyncio.get_running_loop()
    while not all(s.get("up") for s in cell.services().values()):
        if loop.time() > deadline:
            return "services not up: " + ", ".join(
                name for name, s in cell.services().items() if not s.get("up")
            )
        await asyncio.sleep(0.1)
    await mock.request({"op": "clear", "all": True})
    while True:
        reset = await mock.request({"op": "inject", "kind": "safety-reset"})
        if reset.get("ok") or not reset.get("remaining_causes"):
            break
        if loop.time() > deadline:
            return f"safety reset refused: {reset.get('error')}"
        await asyncio.sleep(0.1)
    await _end_jobs(sessions, jobs)
    mode = (recorder.last("mock") or {}).get("ROBOT_MODE")
    if mode not in (None, IDLE):
        await sessions.call(SUPERVISOR, "POST", "/api/cell/stop", {"reason": f"{COMMENT}: restore"})
    await _reject_pending(sessions, jobs)
    await _settle_alarms(sessions)
    while True:
        await _reset_drives(sessions)
        pending = [
            a["id"] for a in await sessions.get_json("/api/approvals", params={"state": "pending"})
        ]
        latched = [a["key"] for a in await sessions.get_json("/api/alarms") if a.get("latched")]
        drives = await _drive_problems(sessions)
        problems = _problems(recorder, cell, pending, latched, drives)
        if problems and loop.time() > deadline:
            return "not clean in time: " + "; ".join(problems)
        if not problems:
            return ""
        if pending:
            await _reject_pending(sessions, jobs)
        if latched:
            await _settle_alarms(sessions)
        await asyncio.sleep(0.1)


async def _end_jobs(sessions: Sessions, jobs: list[str]) -> None:
    # Any open job, not only the drill's: one left Interrupted by an earlier run holds the
    # sequencer, and the next drill's job would never start.
    listed = await sessions.get_json("/api/jobs")
    open_jobs = [str(j["id"]) for j in listed if j.get("state") in _OPEN_STATES]
    for job_id in dict.fromkeys([*jobs, *open_jobs]):
        path = f"/api/jobs/{quote(job_id, safe='')}"
        response = await sessions.call(SUPERVISOR, "GET", path)
        if response.status_code != 200:
            continue  # never stored, or already cleared
        state = response.json().get("state")
        if state == "NotAllowedToStart":
            await sessions.call(SUPERVISOR, "POST", f"{path}/cancel", {})
        elif state in _OPEN_STATES:
            await sessions.call(SUPERVISOR, "POST", f"{path}/abort", {})
        await sessions.call(SUPERVISOR, "POST", f"{path}/clear", {})


async def _reject_pending(sessions: Sessions, jobs: list[str]) -> None:
    pending = await sessions.get_json("/api/approvals", params={"state": "pending"})
    if not pending:
        return
    async with seat(sessions, SUPERVISOR):
        for approval in pending:
            await sessions.call(
                SUPERVISOR,
                "POST",
                f"/api/approvals/{approval['id']}/reject",
                {"password": f"{SUPERVISOR}-sim", "comment": f"{COMMENT}: cell restored"},
            )


async def _settle_alarms(sessions: Sessions) -> None:
    alarms = await sessions.get_json("/api/alarms")
    latched = [a for a in alarms if a.get("latched")]
    unacked = [a for a in alarms if str(a.get("state", "")).startswith(("unack", "returned_unack"))]
    if latched:
        async with seat(sessions, SUPERVISOR):
            for alarm in latched:
                await sessions.call(
                    SUPERVISOR,
                    "POST",
                    f"/api/alarms/{quote(alarm['key'], safe='')}/reset",
                    {"comment": f"{COMMENT}: cell restored"},
                )
    for alarm in unacked:
        # An unacknowledged alarm left over would make the next drill's alarm expectations
        # read an old activation.
        await sessions.call(
            SUPERVISOR,
            "POST",
            f"/api/alarms/{quote(alarm['key'], safe='')}/ack",
            {"comment": f"{COMMENT}: cell restored"},
        )


async def _drive_problems(sessions: Sessions) -> list[str]:
    board = await sessions.get_json("/api/drives")
    if not board.get("live"):
        return ["drive state unknown"]
    return [str(d["problem"]) for d in board.get("drives", []) if d.get("problem")]


async def _reset_drives(sessions: Sessions) -> None:
    """A drive the drill left faulted or heartbeat-lost gets a fault reset, asked by an operator
    and signed by the supervisor, as at the console (a drive missing boots again by itself)."""
    board = await sessions.get_json("/api/drives")
    for drive in board.get("drives", []) if board.get("live") else []:
        if "fault_reset" not in drive.get("actions", []):
            continue
        name = quote(str(drive["name"]), safe="")
        asked = await sessions.call(DRIVE_REQUESTER, "POST", f"/api/drives/{name}/fault-reset", {})
        if asked.status_code != 202:
            continue  # not yet allowed (the fault is still there, safety not back): again later
        async with seat(sessions, SUPERVISOR):
            await sessions.call(
                SUPERVISOR,
                "POST",
                f"/api/approvals/{asked.json()['approval_id']}/approve",
                {"password": f"{SUPERVISOR}-sim", "comment": f"{COMMENT}: cell restored"},
            )
