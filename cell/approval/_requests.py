"""Approval requests and the desk, as the approval service serves them (DESIGN §7).

A request is checked and recorded (database, then ledger), waits for a person's signature, and
expires unsigned after `settings.approval_expiry_s`. A signature is verified by this service,
against the identity store, whatever the relaying web page claims: the password, the signer's
role, the four-eyes policy of the action, the request's state and expiry, and for an approval the
cell's state now (safety ok, mode auto, remote commands enabled, robot not faulted). An approval
mints a CycleLease; the approval then moves approved -> executing (durably, before any command)
-> executed or failed, and never back, so it cannot execute twice, also across a crash: a restart
turns whatever was approved or executing into `failed`.

`ApprovalService` wires the parts: the policy of each action (`_approvalpolicy`), the state
machine and expiry (`_approvalstates`), the signatures (`_signing`), fault resets
(`_faultreset`), drive commands (`_drivecommands`, checked by `_drivechecks`), what a restart
does (`_recovery`) and the ledger entries (`_approvalaudit`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import secrets
from collections.abc import Mapping

from cell._alarmcaps import ActiveAlarms
from cell._approvalcaps import AskOutcome, LeaseOffer
from cell._approvaltypes import (
    ApprovalAction,
    ApprovalRecord,
    ApprovalRequest,
    ApprovalState,
    Decision,
    LeaseInfo,
    PendingApprovals,
    Signature,
)
from cell._clock import Clock
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._runtime import ServiceTasks
from cell._types import CellStatus, SafetySnapshot
from cell.approval._accounts import normalize_user_name
from cell.approval._approvalaudit import ApprovalAudit
from cell.approval._approvalpolicy import POLICIES, ActionPolicy, check_request
from cell.approval._approvalstates import ApprovalStates
from cell.approval._drivecommands import DriveCommands, DrivePort
from cell.approval._faultreset import FaultReset
from cell.approval._frames import CommandPort, FrameIssuer
from cell.approval._identity import LEDGER_DOWN, IdentityService, Recorder
from cell.approval._leaseregistry import LeaseRegistry
from cell.approval._leases import CycleLease
from cell.approval._leaseterms import LeaseEnd, LeaseGrantInfo, LeasePolicy, ProgramTiming
from cell.approval._motion import GuardPolicy, MotionGuard
from cell.approval._preconditions import request_precondition
from cell.approval._recovery import recover, stop_after_restart
from cell.approval._signing import Signing
from cell.approval._store import ApprovalStore

log = logging.getLogger(__name__)


class _Ticket:
    """One request, as its requester follows it."""

    def __init__(self, service: ApprovalService, approval_id: str) -> None:
        self._service = service
        self._approval_id = approval_id

    async def status(self) -> ApprovalRecord:
        """The request as it stands."""
        record = await self._service.get(self._approval_id)
        if record is None:  # records are never deleted; this would be a corrupt store
            raise LookupError(f"approval {self._approval_id} vanished from the store")
        return record

    async def lease(self) -> LeaseOffer:
        """Wait until the request is decided."""
        return await self._service.wait_for_lease(self._approval_id)

    async def cancel(self) -> None:
        """Withdraw the request."""
        await self._service.cancel(self._approval_id)


class ApprovalService:
    """Requests, the desk and the leases: the approval service's logic, without any wire."""

    def __init__(
        self,
        *,
        store: ApprovalStore,
        identity: IdentityService,
        clock: Clock,
        port: CommandPort,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        record: Recorder,
        programs: tuple[int, ...],
        expiry_s: float,
        policies: Mapping[ApprovalAction, ActionPolicy] = POLICIES,
        lease_policy: LeasePolicy | None = None,
        alarms: Feed[ActiveAlarms | None],
        timings: Mapping[int, ProgramTiming] | None = None,
        guard_policy: GuardPolicy | None = None,
        frames: FrameIssuer | None = None,
        drives: Feed[DriveBoard] | None = None,
        drive_port: DrivePort | None = None,
    ) -> None:
        self._store = store
        self._identity = identity
        self._clock = clock
        self._port = port
        self._safety = safety
        self._status = status
        self._record = record
        self._programs = frozenset(programs)
        self._timings: dict[int, ProgramTiming] = dict(timings or {})
        # The active alarms as the alarms service shows them; None while it cannot be reached.
        self._alarms = alarms
        self._guard_policy = guard_policy
        self._guard: MotionGuard | None = None
        self._expiry_ns = round(expiry_s * 1e9)
        self._expiry_s = expiry_s
        self._policies = policies
        self._lease_policy = lease_policy or LeasePolicy()
        self._frames = frames or FrameIssuer(
            clock, store.reserve_frame_seqs, deadline_s=self._lease_policy.frame_deadline_s
        )
        self._audit = ApprovalAudit(record, safety)
        self._states = ApprovalStates(store, clock, self._audit)
        self._group: asyncio.TaskGroup | None = None
        self._tasks: ServiceTasks | None = None
        self._leases: LeaseRegistry | None = None
        # The drive board as gateways.canopen shows it (None: the cell has no drives); its drives
        # are the ones the settings name, whatever the gateway says.
        self._drives = drives
        self._drive_names = (
            frozenset(d.name for d in drives.latest.drives) if drives else frozenset()
        )
        self._drive_commands = DriveCommands(
            store=store,
            execution=self._states,
            port=drive_port,
            frames=self._frames,
            safety=safety,
            status=status,
            alarms=alarms,
            drives=drives,
            cycle_running=lambda: self._leases is not None and self._leases.covers_motion(),
            audit=self._audit,
            policy=self._lease_policy,
        )
        self._fault_reset = FaultReset(
            store=store,
            execution=self._states,
            port=port,
            frames=self._frames,
            safety=safety,
            status=status,
            alarms=alarms,
            audit=self._audit,
            policy=self._lease_policy,
        )
        self._signing = Signing(
            store=store,
            identity=identity,
            states=self._states,
            clock=clock,
            policies=policies,
            safety=safety,
            status=status,
            alarms=alarms,
            audit=self._audit,
            mint=self._mint,
            fault_reset=self._fault_reset,
            drive_commands=self._drive_commands,
            drives=drives,
        )

    # -- lifecycle -------------------------------------------------------------------------

    async def __aenter__(self) -> ApprovalService:
        self._group = asyncio.TaskGroup()
        await self._group.__aenter__()
        self._tasks = ServiceTasks(self._group)
        self._leases = LeaseRegistry(self._tasks)
        try:
            await self._recover()
        except BaseException:
            await self.aclose()
            raise
        self._tasks.create_task(self._states.expire_forever())
        self._guard = MotionGuard(
            clock=self._clock,
            port=self._port,
            frames=self._frames,
            safety=self._safety,
            status=self._status,
            covered=self._leases.covers_motion,
            record=self._record,
            policy=self._guard_policy,
        )
        self._tasks.create_task(self._guard.run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Stop every running lease's cycle, then the service's tasks. Idempotent."""
        group, self._group = self._group, None
        if group is None:
            return
        try:
            if self._leases is not None:
                await self._leases.shut_down()
        finally:
            assert self._tasks is not None
            self._tasks.cancel_all()
            await group.__aexit__(None, None, None)

    def statistics(self) -> dict[str, int]:
        """Counters for diagnostics."""
        live = len(self._registry.live()) if self._leases is not None else 0
        guarded = self._guard.statistics().stops_sent if self._guard is not None else 0
        return self._states.counts | {"leases_live": live, "unleased_motion_stops": guarded}

    @property
    def _registry(self) -> LeaseRegistry:
        if self._leases is None:
            raise RuntimeError("the approval service is not running (use `async with`)")
        return self._leases

    # -- recovery --------------------------------------------------------------------------

    async def _recover(self) -> None:
        """After a start: restore what may wait, expire what is late, fail what was underway."""
        now_ns = self._clock.wall_ns()
        interrupted_running = await recover(self._store, self._states, self._audit, now_ns)
        if interrupted_running:
            await stop_after_restart(
                interrupted_running,
                port=self._port,
                frames=self._frames,
                safety=self._safety,
                record=self._record,
            )

    # -- asking ----------------------------------------------------------------------------

    async def ask(self, request: ApprovalRequest) -> AskOutcome:
        """Check a request and record it; every request, refused or not, goes to the ledger."""
        requester = dataclasses.replace(
            request.requester, person=normalize_user_name(request.requester.person)
        )
        request = dataclasses.replace(request, requester=requester)
        why_not = check_request(
            request,
            policies=self._policies,
            programs=self._programs,
            roles_of=self._identity.requester_roles,
            drives=self._drive_names,
        ) or self._request_precondition(request)
        if why_not:
            self._states.counts["refused"] += 1
            await self._audit.entry_quietly(
                "approval.request", "refused", None, request, extra={"reason": why_not}
            )
            return AskOutcome(False, why_not)
        now_ns = self._clock.wall_ns()
        record = ApprovalRecord(
            approval_id="apr-" + secrets.token_hex(8),
            request=request,
            state=ApprovalState.PENDING,
            requested_at_ns=now_ns,
            expires_at_ns=now_ns + self._expiry_ns,
            safety_then=self._safety.latest,
            robot_mode_then=self._status.latest.robot_mode,
        )
        async with self._states.lock:
            try:
                await self._audit.entry("approval.request", "accepted", record, request)
            except Exception as err:
                log.error("request refused: the ledger did not take it (%s)", err)
                return AskOutcome(False, LEDGER_DOWN)
            self._store.insert(record)
        self._states.counts["asked"] += 1
        self._states.new_request()
        await self._states.notify()
        ticket = _Ticket(self, record.approval_id)
        return AskOutcome(True, "waiting for approval", record.approval_id, ticket)

    def _request_precondition(self, request: ApprovalRequest) -> str:
        """Why the cell cannot take the request now, or "" (checked again at signing and at
        execution)."""
        if request.action.drive_action:
            return self._drive_commands.precondition(request)
        return request_precondition(
            request.action,
            self._safety.latest,
            self._status.latest,
            self._alarms.latest,
            self._drives.latest if self._drives is not None else None,
        )

    async def ticket(self, approval_id: str) -> _Ticket | None:
        """A ticket for an existing request."""
        return _Ticket(self, approval_id) if self._store.get(approval_id) is not None else None

    async def wait_for_lease(self, approval_id: str) -> LeaseOffer:
        """Wait until the request is decided; the lease when it was approved."""
        await self._states.wait_decided(approval_id)
        record = self._store.get(approval_id)
        if record is None:
            return LeaseOffer(False, f"no approval request {approval_id!r}")
        lease = self._registry.for_approval(approval_id)
        if record.state in (ApprovalState.APPROVED, ApprovalState.EXECUTING) and lease is not None:
            lease.handed_out()
            return LeaseOffer(True, f"approved by {record.decided_by}", lease)
        return LeaseOffer(False, self._not_granted_text(record))

    @staticmethod
    def _not_granted_text(record: ApprovalRecord) -> str:
        state = record.state
        if state is ApprovalState.REJECTED:
            return f"rejected by {record.decided_by}: {record.comment}"
        if state is ApprovalState.EXPIRED:
            return "the request expired before anyone signed it"
        if state is ApprovalState.CANCELLED:
            return "the request was cancelled" + (f" ({record.reason})" if record.reason else "")
        if state is ApprovalState.EXECUTED:
            return "the approval has already been executed; ask again for another run"
        return f"the request is {state.value}" + (f": {record.reason}" if record.reason else "")

    async def cancel(self, approval_id: str) -> None:
        """The requester withdraws a request that is pending, or approved and not yet run."""
        lease: CycleLease | None = None
        async with self._states.lock:
            record = self._store.get(approval_id)
            if record is None or record.state not in (
                ApprovalState.PENDING,
                ApprovalState.APPROVED,
            ):
                return
            cancelled = self._store.transition(
                approval_id,
                [record.state],
                ApprovalState.CANCELLED,
                reason="withdrawn by the requester",
            )
            if cancelled is None:
                return
            await self._audit.entry_quietly(
                "approval.cancel",
                "cancelled",
                cancelled,
                cancelled.request,
                extra={"previous_state": record.state.value},
            )
            lease = self._registry.for_approval(approval_id)
        await self._states.notify()
        if lease is not None:
            await lease.end(LeaseEnd.CANCELLED, "the request was withdrawn by its requester")

    # -- the desk --------------------------------------------------------------------------

    async def pending(self) -> PendingApprovals:
        """The requests waiting for a signature, oldest first, and the safety state now."""
        now_ns = self._clock.wall_ns()
        records = tuple(
            record
            for record in self._store.in_states([ApprovalState.PENDING])
            if record.expires_at_ns > now_ns
        )
        return PendingApprovals(records=records, safety_now=self._safety.latest)

    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request in any state."""
        return self._store.get(approval_id)

    async def history(self, limit: int) -> list[ApprovalRecord]:
        """The newest requests in any state, newest first."""
        return self._store.history(min(max(limit, 0), 1000))

    async def leases(self) -> list[LeaseInfo]:
        """The leases in force."""
        return [lease.info() for lease in self._registry.live()]

    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Verify a signature and decide the request, or say why not (and ledger the refusal)."""
        return await self._signing.sign(approval_id, signature)

    def _mint(self, record: ApprovalRecord, approver: str, terminal: str) -> CycleLease:
        lease = CycleLease(
            LeaseGrantInfo(
                lease_id="lease-" + secrets.token_hex(6),
                record=record,
                approver=approver,
                approver_terminal=terminal,
                mode_at_approval=self._safety.latest.mode,
            ),
            clock=self._clock,
            port=self._port,
            frames=self._frames,
            safety=self._safety,
            status=self._status,
            record=self._record,
            execution=self._states,
            policy=self._lease_policy,
            timing=self._timings.get(record.request.program),
            alarms=self._alarms,
            drives=self._drives,
        )
        self._registry.add(lease)
        return lease

    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on the signature of a supervisor, an admin or its approver."""
        return await self._signing.revoke_lease(lease_id, self._registry.get(lease_id), signature)

    # -- the state machine, as leases drive it -----------------------------------------------

    async def begin_execution(self, approval_id: str) -> str:
        """Approved -> executing, durably, before the first command; "" or why not."""
        return await self._states.begin_execution(approval_id)

    async def end_execution(
        self, approval_id: str, *, started: bool, succeeded: bool, cancelled: bool, reason: str
    ) -> None:
        """Settle an approval when its lease ends: executed, failed or cancelled."""
        await self._states.end_execution(
            approval_id, started=started, succeeded=succeeded, cancelled=cancelled, reason=reason
        )

    # -- expiry ----------------------------------------------------------------------------

    async def expire_due(self) -> int:
        """Expire every pending request whose time is up; how many."""
        return await self._states.expire_due()
