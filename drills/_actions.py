"""Carrying out a drill's actions: the mock's control socket, the console's HTTP API as the sim
users, the runner's MES client, a signal to one service."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import quote

from drills._cellproc import CellHandle
from drills._mesclient import MesClient, MesError
from drills._model import (
    Action,
    Approve,
    Clear,
    CreateJob,
    DriveCall,
    FaultReset,
    Inject,
    JobCall,
    JobSpec,
    Kill,
    MesCall,
    ResetAlarm,
    Stop,
    Wait,
)
from drills._observe_console import ConsoleError, ConsoleObserver, Sessions
from drills._observe_mock import MockControl, MockError

# How long `approve` waits for the drill's approval to be pending (asked a moment after the job).
APPROVAL_WAIT_S = 5.0
COMMENT = "fault drill"
# Who frees the control seat when a drill's user may not take it over (a supervisor).
SEAT_FREER = "sup1"


class ActionError(Exception):
    """An action that could not be carried out; the step is an ERROR with this message."""


@dataclass
class DrillContext:
    """What a drill's actions reach: the cell's faces, and the drill's own job ids."""

    cell: CellHandle
    sessions: Sessions
    mock: MockControl
    console: ConsoleObserver
    requester: str
    suffix: str  # appended to drill-local job ids, unique per drill and run
    mes: MesClient | None = None
    jobs: dict[str, str] = field(default_factory=dict)  # drill-local id -> the cell's id

    def job_id(self, local: str) -> str:
        """The cell's id of a drill-local job id (made unique on first use)."""
        return self.jobs.setdefault(local, f"{local}-{self.suffix}")

    def is_drill_job(self, cell_id: str) -> bool:
        """Whether the cell's job id is one of this drill's."""
        return cell_id in self.jobs.values()


def _refused(what: str, response: Any) -> ActionError:
    try:
        detail = response.json().get("error") or response.text
    except ValueError:
        detail = response.text
    return ActionError(f"{what}: HTTP {response.status_code}: {str(detail)[:300]}")


async def perform(ctx: DrillContext, action: Action) -> str:
    """Carry out one action; returns what was done in words, ActionError if it could not be."""
    try:
        return await _perform(ctx, action)
    except (ConsoleError, MockError, MesError) as err:
        raise ActionError(str(err)) from err


async def _perform(ctx: DrillContext, action: Action) -> str:
    match action:
        case Inject():
            answer = await ctx.mock.request(
                {"op": "inject", "kind": action.kind, "args": dict(action.args)}
            )
            if not answer.get("ok"):
                raise ActionError(f"the mock refused inject {action.kind}: {answer.get('error')}")
            return f"injected {action.kind}"
        case Clear():
            message: dict[str, Any] = (
                {"op": "clear", "all": True}
                if action.kind == "all"
                else {"op": "clear", "kind": action.kind}
            )
            answer = await ctx.mock.request(message)
            if not answer.get("ok"):
                raise ActionError(f"the mock refused clear {action.kind}: {answer.get('error')}")
            return f"cleared {action.kind}"
        case Wait():
            await asyncio.sleep(action.ms / 1000)
            return f"waited {action.ms} ms"
        case CreateJob():
            return await create_job(ctx, action.job, ctx.requester)
        case JobCall():
            return await _job_call(ctx, action)
        case Approve():
            return await approve(ctx, action.user)
        case Stop():
            response = await ctx.sessions.call(
                action.user, "POST", "/api/cell/stop", {"reason": f"{COMMENT}: stop"}
            )
            if response.status_code != 200:
                raise _refused("cell stop", response)
            body = response.json()
            return f"cell stop: {body.get('outcome')} ({body.get('detail')})"
        case FaultReset():
            response = await ctx.sessions.call(action.user, "POST", "/api/cell/fault-reset", {})
            if response.status_code not in (200, 202):
                raise _refused("fault reset request", response)
            return "fault reset requested"
        case DriveCall():
            path = f"/api/drives/{quote(action.drive, safe='')}/{action.call}"
            response = await ctx.sessions.call(action.user, "POST", path, {})
            if response.status_code != 202:
                raise _refused(f"drive {action.call} of {action.drive}", response)
            return f"drive {action.call} of {action.drive} requested"
        case ResetAlarm():
            async with seat(ctx.sessions, action.user):
                response = await ctx.sessions.call(
                    action.user,
                    "POST",
                    f"/api/alarms/{quote(action.key, safe='')}/reset",
                    {"comment": COMMENT},
                )
            if response.status_code != 200:
                raise _refused(f"reset {action.key}", response)
            return f"alarm {action.key} reset"
        case Kill():
            return _kill(ctx.cell, action.service)
        case MesCall():
            if ctx.mes is None:
                raise ActionError("no MES client (the runner did not connect one)")
            if action.job is not None:
                ctx.job_id(action.job.id)
            return await ctx.mes.call(action.call, action.job)
    raise ActionError(f"unknown action {action!r}")


async def create_job(ctx: DrillContext, job: JobSpec, user: str) -> str:
    """POST /api/jobs as `user`, under the job's unique id."""
    cell_id = ctx.job_id(job.id)
    response = await ctx.sessions.call(
        user,
        "POST",
        "/api/jobs",
        {
            "id": cell_id,
            "program": job.program,
            "runs_planned": job.runs,
            "priority": job.priority,
            "start": job.start,
        },
    )
    if response.status_code != 201:
        raise _refused(f"create job {cell_id}", response)
    return f"job {cell_id} created" + (" and asked to start" if job.start else "")


async def _job_call(ctx: DrillContext, action: JobCall) -> str:
    cell_id = ctx.job_id(action.id)
    path = f"/api/jobs/{quote(cell_id, safe='')}/{action.call}"
    # Resuming leads to motion: it needs the control seat, like signing.
    if action.call == "resume":
        async with seat(ctx.sessions, action.user):
            response = await ctx.sessions.call(action.user, "POST", path, {})
    else:
        response = await ctx.sessions.call(action.user, "POST", path, {})
    if response.status_code != 200:
        raise _refused(f"{action.call} {cell_id}", response)
    return f"{action.call} {cell_id}: done"


async def approve(ctx: DrillContext, user: str) -> str:
    """Sign the drill's oldest pending approval as `user` (taking the control seat for it)."""
    approval = await _oldest_pending(ctx)
    async with seat(ctx.sessions, user):
        response = await ctx.sessions.call(
            user,
            "POST",
            f"/api/approvals/{approval['id']}/approve",
            {"password": f"{user}-sim", "comment": COMMENT},
        )
    if response.status_code != 200:
        raise _refused(f"approve {approval['id']}", response)
    return f"approved {approval['id']} ({approval.get('action')}) as {user}"


async def _oldest_pending(ctx: DrillContext) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + APPROVAL_WAIT_S
    while True:
        # The list itself, not only the event stream: its watcher looks every 0.25 s.
        pending: list[dict[str, Any]] = await ctx.sessions.get_json(
            "/api/approvals", params={"state": "pending"}
        )
        mine = [a for a in pending if not a.get("job_id") or ctx.is_drill_job(str(a.get("job_id")))]
        if mine:
            oldest: dict[str, Any] = min(mine, key=lambda a: str(a.get("requested_at")))
            return oldest
        if loop.time() >= deadline:
            raise ActionError(f"no pending approval of this drill within {APPROVAL_WAIT_S:.0f} s")
        await asyncio.sleep(0.05)


class seat:
    """The control seat held by `user` for the block (taken over by a supervisor if needed)."""

    def __init__(self, sessions: Sessions, user: str) -> None:
        self._sessions = sessions
        self._user = user

    async def __aenter__(self) -> None:
        taken = await self._sessions.call(self._user, "POST", "/api/seat/take")
        if taken.status_code == 200:
            return
        over = await self._sessions.call(self._user, "POST", "/api/seat/take-over")
        if over.status_code == 200:
            return
        # Held by someone else (the person who started the drill from the console, say) and
        # this user may not take it over: a supervisor frees it, as one would at the cell.
        freed = await self._sessions.call(SEAT_FREER, "POST", "/api/seat/take-over")
        if freed.status_code == 200:
            await self._sessions.call(SEAT_FREER, "POST", "/api/seat/release")
            taken = await self._sessions.call(self._user, "POST", "/api/seat/take")
            if taken.status_code == 200:
                return
        raise _refused(f"take the control seat as {self._user}", taken)

    async def __aexit__(self, *exc: object) -> None:
        with contextlib.suppress(ConsoleError):
            await self._sessions.call(self._user, "POST", "/api/seat/release")


def _kill(cell: CellHandle, service: str) -> str:
    info = cell.services().get(service)
    if not info or not isinstance(info.get("pid"), int):
        raise ActionError(f"{service}: no pid in {cell.state_dir / 'run.json'}")
    pid = int(info["pid"])
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError as err:
        raise ActionError(f"{service} (pid {pid}) is not running") from err
    except PermissionError as err:
        raise ActionError(f"{service} (pid {pid}): not allowed to signal it ({err})") from err
    return f"SIGKILL to {service} (pid {pid}, generation {info.get('generation')})"
