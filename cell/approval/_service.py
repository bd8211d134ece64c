"""The `cell.approval` process: identity, requests, signatures and leases behind capabilities.

It holds CellCommand, SafetyState, CellStatus, DriveCommand, DriveStatus and its AuditWriter
from the launcher and serves ApprovalRequests (to jobs), ApprovalDesk, Identity and UserAdmin
(to web). The logic lives in
plain classes (`IdentityService`, `UserAdminService`, `ApprovalService`); this module only wires
them to the grants and the databases under `<state_dir>/approval/`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Iterable

from cell._alarmcaps import ActiveAlarms
from cell._approvalcaps import (
    CertificateSessionsServer,
    IdentityServer,
    UserAdminServer,
    approval_desk_minter,
    approval_requests_minter,
)
from cell._authority import relayed_by
from cell._caps import CellCommandClient
from cell._clock import Clock
from cell._config import ProgramSpec, drive_nodes
from cell._drivecaps import DriveCommandClient
from cell._drivemirror import mirror_drives
from cell._drivetypes import DriveAction, DriveBoard
from cell._errors import CapabilityError, CapabilityRevoked
from cell._feed import Feed
from cell._mirror import mirror_alarms, mirror_safety, mirror_status, unknown_safety
from cell._runtime import Exports, Grants, ServiceContext
from cell._types import (
    CellStatus,
    CommandFrame,
    CommandKind,
    CommandResult,
    SafetySnapshot,
)
from cell.approval._accounts import default_hasher, sim_hasher
from cell.approval._frames import FrameIssuer
from cell.approval._identity import IdentityService
from cell.approval._identitystore import IdentityStore, identity_db_path
from cell.approval._leaseterms import LeasePolicy, ProgramTiming
from cell.approval._requests import ApprovalService
from cell.approval._store import ApprovalStore, approvals_db_path
from cell.approval._useradmin import UserAdminService

log = logging.getLogger(__name__)

HOUSEKEEPING_PERIOD_S = 2.0
# A stop waits this long for a restarted gateway (a moving command only until its deadline).
STOP_REGRANT_WAIT_S = 2.5
FIRST_STATE_TIMEOUT_S = 2.0


class _GrantedCommandPort:
    """CellCommand through the grant, re-granted once when the gateway was restarted."""

    def __init__(self, grants: Grants, clock: Clock, frames: FrameIssuer) -> None:
        self._grants = grants
        self._clock = clock
        self._frames = frames
        self._client = CellCommandClient(grants.raw("cellCommand"))

    async def execute(
        self, kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        """Send one command; raises CapabilityError when the gateway cannot be reached."""
        try:
            return await self._client.execute(kind, frame, program)
        except CapabilityRevoked:
            # Refused by the launcher's wrapper before it reached the gateway, so sending it
            # once more through a fresh grant cannot run the command twice. A moving command
            # goes again as it was decided, so a deadline that passes while the gateway comes
            # back gets it rejected as late; a stop is decided anew, with a fresh frame.
            remaining_s = max(0.1, (frame.deadline_ns - self._clock.monotonic_ns()) / 1e9)
            if kind is CommandKind.STOP:
                remaining_s = max(remaining_s, STOP_REGRANT_WAIT_S)
            try:
                cap = await asyncio.wait_for(self._grants.regrant("cellCommand"), remaining_s)
            except TimeoutError as err:
                raise CapabilityError("the PLC gateway is not back yet") from err
            self._client = CellCommandClient(cap)
            if kind is CommandKind.STOP:
                frame = self._frames.renewed(frame)
            return await self._client.execute(kind, frame, program)


class _GrantedDrivePort:
    """DriveCommand through the grant, re-granted once when the CANopen gateway was restarted."""

    def __init__(self, grants: Grants, clock: Clock) -> None:
        self._grants = grants
        self._clock = clock
        self._client = DriveCommandClient(grants.raw("driveCommand"))

    async def execute(self, action: DriveAction, frame: CommandFrame, name: str) -> CommandResult:
        """Send one drive command; raises CapabilityError when the gateway cannot be reached."""
        try:
            return await self._client.execute(action, frame, name)
        except CapabilityRevoked:
            # Refused by the launcher's wrapper before it reached the gateway: sending it once
            # more through a fresh grant cannot command the drive twice. It goes as it was
            # decided, so a deadline that passes meanwhile gets it rejected as late.
            remaining_s = max(0.1, (frame.deadline_ns - self._clock.monotonic_ns()) / 1e9)
            try:
                cap = await asyncio.wait_for(self._grants.regrant("driveCommand"), remaining_s)
            except TimeoutError as err:
                raise CapabilityError("the CANopen gateway is not back yet") from err
            self._client = DriveCommandClient(cap)
            return await self._client.execute(action, frame, name)


def program_timings(programs: Iterable[ProgramSpec]) -> dict[int, ProgramTiming]:
    """What a lease needs to know of each configured program: its cycle time and how it stops."""
    return {
        spec.number: ProgramTiming(cycle_s=spec.cycle_s, stop_at_cycle_end=spec.stop_at_cycle_end)
        for spec in programs
    }


async def _first_state(feed: Feed[SafetySnapshot], status: Feed[CellStatus], clock: Clock) -> None:
    # Recovery records the cell's state in the ledger; give the mirrors a moment to fill in.
    waited = 0.0
    while (feed.version == 0 or status.version == 0) and waited < FIRST_STATE_TIMEOUT_S:
        await clock.sleep(0.02)
        waited += 0.02


async def _housekeeping(identity: IdentityService, clock: Clock) -> None:
    """Copy user changes made by `cell user` into the ledger; drop expired sessions; log the
    refused logins due."""
    failing = False
    while True:
        try:
            copied = await identity.ledger_user_changes()
            if copied:
                log.info("recorded %d user change(s) in the ledger", copied)
            identity.end_expired_sessions()
            identity.report_refused_logins()
            if failing:
                log.info("identity housekeeping works again")
                failing = False
        except Exception as err:  # the ledger or the database is busy: try again next round
            if not failing:
                log.warning(
                    "identity housekeeping failed, retrying every %.0f s: %s",
                    HOUSEKEEPING_PERIOD_S,
                    err,
                )
                failing = True
        await clock.sleep(HOUSEKEEPING_PERIOD_S)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Open the identity and approval stores, recover, and serve the four capabilities."""
    settings = context.settings
    clock = context.clock
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    context.tasks.create_task(
        mirror_safety(context.grants, safety, clock, settings.plc_data_age_limit_ms)
    )
    context.tasks.create_task(mirror_status(context.grants, status, clock))
    # The alarm list: unknown (None) until the alarms service, which starts after this one, is up.
    alarms: Feed[ActiveAlarms | None] = Feed(None)
    context.tasks.create_task(mirror_alarms(context.grants, alarms, clock))
    drives: Feed[DriveBoard] = Feed(
        DriveBoard.unknown(drive_nodes(settings), "", "nothing heard from gateways.canopen yet")
    )
    context.tasks.create_task(
        mirror_drives(context.grants, drives, clock, settings.canopen_data_age_limit_ms)
    )
    record = context.recorder()
    hasher = sim_hasher() if settings.sim else default_hasher()
    identity_store = IdentityStore(
        identity_db_path(settings.state_path), hasher, clock.wall_ns, actor="service"
    )
    approval_store = ApprovalStore(approvals_db_path(settings.state_path))
    try:
        identity = IdentityService(identity_store, clock, record)
        identity.prepare_users(sim=settings.sim)
        context.tasks.create_task(_housekeeping(identity, clock))
        await _first_state(safety, status, clock)
        frames = FrameIssuer(
            clock, approval_store.reserve_frame_seqs, deadline_s=LeasePolicy().frame_deadline_s
        )
        async with ApprovalService(
            store=approval_store,
            identity=identity,
            clock=clock,
            port=_GrantedCommandPort(context.grants, clock, frames),
            frames=frames,
            alarms=alarms,
            safety=safety,
            status=status,
            record=record,
            programs=tuple(spec.number for spec in settings.programs),
            expiry_s=settings.approval_expiry_s,
            timings=program_timings(settings.programs),
            drives=drives,
            drive_port=_GrantedDrivePort(context.grants, clock),
        ) as approvals:
            log.info(
                "approval service up",
                extra={
                    "programs": [spec.number for spec in settings.programs],
                    "expiry_s": settings.approval_expiry_s,
                },
            )
            yield Exports(
                servers={
                    "approvalDeskMinter": approval_desk_minter(approvals, record),
                    "approvalRequestsMinter": approval_requests_minter(
                        approvals, record, relayed_by
                    ),
                    "identity": IdentityServer(identity),
                    "certificateSessions": CertificateSessionsServer(identity),
                    "userAdmin": UserAdminServer(
                        UserAdminService(identity, identity_store, record)
                    ),
                }
            )
    finally:
        approval_store.close()
        identity_store.close()
