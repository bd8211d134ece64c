"""`GET /api/drives` and `POST /api/drives/{name}/{enable,disable,fault-reset}`.

The console reads the drive board (the CANopen gateway's, mirrored and aged here) and only asks:
a drive enable, disable or fault reset goes to the jobs service as an approval request, waits for
a second person's signature on the approvals page, and is then executed by the approval service
through the gateway, which checks the drive and the cell again. Nothing here reaches the bus.
"""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, Path, status
from pydantic import BaseModel, ConfigDict, Field

from cell._drivetypes import DriveAction
from web._auth import Caller, CallerDep
from web._console import Console, ConsoleDep
from web._drivemodels import ACTION_TEXT, DrivesOut, drives_from
from web._errors import COMMON_RESPONSES, ApiError, Responses, answer
from web._hub import StatusHub

router = APIRouter(prefix="/api/drives", tags=["drives"], responses=COMMON_RESPONSES)

DRIVES_TOPIC = "drives"
# The event stream's drives topic is re-read this often (the heartbeat ages move on, and a
# board that goes stale must read as unknown without waiting for the next push).
DRIVES_PERIOD_S = 0.25
_NAME_MAX = 64


class DriveRequestOut(BaseModel):
    """The request filed: it waits for a second person on the approvals page."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    approval_id: str = Field(description="The approval request to sign on the approvals page.")
    drive: str
    action: DriveAction
    detail: str


_RESPONSES: Responses = {
    404: answer("No drive of that name is configured."),
    409: answer("The drive or the cell cannot take it now (the reason says why)."),
}

DriveName = Path(min_length=1, max_length=_NAME_MAX, description="The drive's name (`conveyor`).")


def read_drives(console: Console) -> DrivesOut:
    """The console's drive board as the API says it, now."""
    return drives_from(
        console.drives.latest, console.clock.monotonic_ns(), console.drive_age_limit_ms
    )


@router.get("", response_model=DrivesOut)
async def get_drives(console: ConsoleDep) -> DrivesOut:
    """Every configured drive: NMT and 402 state, heartbeat, last EMCY, what may be asked."""
    return read_drives(console)


async def _ask(console: Console, caller: Caller, name: str, action: DriveAction) -> DriveRequestOut:
    names = [drive.name for drive in console.drives.latest.drives]
    if name not in names:
        known = ", ".join(names) or "none is configured"
        raise ApiError(404, f"there is no drive named {name!r} (the drives: {known})")
    result, approval_id = await console.jobs.request_drive_action(caller.actor, action, name)
    what = f"{ACTION_TEXT[action]} of drive {name}"
    if not result.ok or not approval_id:
        raise ApiError(409, result.detail or f"{what} was not accepted")
    return DriveRequestOut(
        approval_id=approval_id,
        drive=name,
        action=action,
        detail=f"{what} asked: waiting for a second person's approval ({approval_id})",
    )


@router.post(
    "/{name}/enable",
    response_model=DriveRequestOut,
    status_code=status.HTTP_202_ACCEPTED,
    responses=_RESPONSES,
)
async def request_enable(
    caller: CallerDep, console: ConsoleDep, name: str = DriveName
) -> DriveRequestOut:
    """Ask for the drive to be brought to Operation enabled; a second person approves it."""
    return await _ask(console, caller, name, DriveAction.ENABLE)


@router.post(
    "/{name}/disable",
    response_model=DriveRequestOut,
    status_code=status.HTTP_202_ACCEPTED,
    responses=_RESPONSES,
)
async def request_disable(
    caller: CallerDep, console: ConsoleDep, name: str = DriveName
) -> DriveRequestOut:
    """Ask for the drive to be switched off (disable voltage); a second person approves it."""
    return await _ask(console, caller, name, DriveAction.DISABLE)


@router.post(
    "/{name}/fault-reset",
    response_model=DriveRequestOut,
    status_code=status.HTTP_202_ACCEPTED,
    responses=_RESPONSES,
)
async def request_fault_reset(
    caller: CallerDep, console: ConsoleDep, name: str = DriveName
) -> DriveRequestOut:
    """Ask for the drive's fault (and a latched heartbeat loss) to be reset; a second person
    approves it."""
    return await _ask(console, caller, name, DriveAction.FAULT_RESET)


async def follow_drives(console: Console, hub: StatusHub) -> None:
    """Publish the `drives` topic on every new board and at least every DRIVES_PERIOD_S (the
    ages move on, and a board going stale must read as unknown); for ever. Nothing is asked of
    another service, so it costs the console almost nothing."""
    changed = asyncio.Event()

    async def follow() -> None:
        async for _ in console.drives.follow():
            changed.set()

    async with asyncio.TaskGroup() as tasks:
        tasks.create_task(follow())
        while True:
            hub.publish(DRIVES_TOPIC, read_drives(console).model_dump_json())
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(DRIVES_PERIOD_S):
                    await changed.wait()
            changed.clear()
