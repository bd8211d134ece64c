"""Approval requests, signatures and the state machine behind them (DESIGN §7).

A request is checked and recorded (database, then ledger), waits for a person's signature, and
expires unsigned after `settings.approval_expiry_s`. A signature is verified here, against the
identity store, whatever the relaying web page claims: the password, the signer's role, the
four-eyes policy of the action, the request's state and expiry, and for an approval the cell's
state now (safety ok, mode auto, remote commands enabled, robot not faulted). An approval mints a
CycleLease; the approval then moves approved -> executing (durably, before any command) ->
executed or failed, and never back, so it cannot execute twice, also across a crash: a restart
turns whatever was approved or executing into `failed`.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import secrets
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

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
    Role,
    Signature,
)
from cell._clock import Clock
from cell._feed import Feed
from cell._runtime import ServiceTasks
from cell._types import (
    AuditEntryDraft,
    CellMode,
    CellStatus,
    CommandKind,
    CommandOutcome,
    CommandResult,
    SafetySnapshot,
)
from cell.approval._identity import (
    LEDGER_DOWN,
    CredentialUse,
    IdentityService,
    Recorder,
    normalize_user_name,
)
from cell.approval._leases import (
    CommandPort,
    CycleLease,
    FrameIssuer,
    LeaseEnd,
    LeaseGrantInfo,
    LeasePolicy,
    LeaseRegistry,
    ProgramTiming,
    alarm_precondition,
    cell_precondition,
    fault_reset_precondition,
)
from cell.approval._motion import GuardPolicy, MotionGuard
from cell.approval._store import ApprovalStore

log = logging.getLogger(__name__)

ASK_ROLES = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN, Role.MES})
SIGN_ROLES = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN})
REVOKE_ROLES = frozenset({Role.SUPERVISOR, Role.ADMIN})
VIAS = frozenset({"web", "mes", "cli"})
MAX_RUNS = 100_000
MAX_TEXT = 128
MAX_COMMENT = 2000
INTERRUPTED = "interrupted by a restart of the approval service; ask again"
_EXPIRY_RECHECK_S = 60.0  # a wall-clock jump cannot keep a request alive longer than this


@dataclass(frozen=True, slots=True)
class ActionPolicy:
    """How one action is approved: whether it can be executed, and the four-eyes rule."""

    action: ApprovalAction
    executable: bool
    four_eyes: bool = True
    # Roles whose holders may approve their own request of this action despite four-eyes.
    self_approval_roles: frozenset[Role] = frozenset()


POLICIES: Mapping[ApprovalAction, ActionPolicy] = {
    ApprovalAction.RUN_PROGRAM: ActionPolicy(ApprovalAction.RUN_PROGRAM, executable=True),
    # After a trip the PLC has aborted the program: resuming is selecting and starting again.
    ApprovalAction.RESUME_AFTER_TRIP: ActionPolicy(
        ApprovalAction.RESUME_AFTER_TRIP, executable=True
    ),
    # A robot fault reset (never a safety reset): executed by this service once signed.
    ApprovalAction.FAULT_RESET: ActionPolicy(ApprovalAction.FAULT_RESET, executable=True),
    # DriveCommand is not granted yet: asking is refused.
    ApprovalAction.DRIVE_ENABLE: ActionPolicy(ApprovalAction.DRIVE_ENABLE, executable=False),
}


def _clock_text(wall_ns: int) -> str:
    return time.strftime("%H:%M:%S", time.localtime(wall_ns / 1e9))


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
        # Decisions are check, ledger, store: one at a time, so two signers cannot both win.
        self._lock = asyncio.Lock()
        self._changed = asyncio.Condition()
        self._new_request = asyncio.Event()
        self._group: asyncio.TaskGroup | None = None
        self._tasks: ServiceTasks | None = None
        self._leases: LeaseRegistry | None = None
        self._counts = {"asked": 0, "refused": 0, "approved": 0, "rejected": 0, "expired": 0}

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
        self._tasks.create_task(self._expire_forever())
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
        return self._counts | {"leases_live": live, "unleased_motion_stops": guarded}

    @property
    def _registry(self) -> LeaseRegistry:
        if self._leases is None:
            raise RuntimeError("the approval service is not running (use `async with`)")
        return self._leases

    # -- recovery --------------------------------------------------------------------------

    async def _recover(self) -> None:
        """After a start: restore what may wait, expire what is late, fail what was underway."""
        now_ns = self._clock.wall_ns()
        for record in self._store.in_states([ApprovalState.PENDING]):
            if now_ns >= record.expires_at_ns:
                await self._expire(record)
            else:
                await self._audit_quietly("approval.restored", "pending", record, record.request)
        interrupted_running: list[str] = []
        for record in self._store.in_states([ApprovalState.APPROVED, ApprovalState.EXECUTING]):
            failed = self._store.transition(
                record.approval_id,
                [record.state],
                ApprovalState.FAILED,
                reason=INTERRUPTED,
            )
            if failed is None:
                continue
            if record.state is ApprovalState.EXECUTING:
                interrupted_running.append(record.approval_id)
            await self._audit_quietly(
                "approval.abandoned",
                "failed",
                failed,
                failed.request,
                person=record.decided_by,
                extra={"previous_state": record.state.value, "reason": INTERRUPTED},
            )
        if interrupted_running:
            await self._stop_after_restart(interrupted_running)

    async def _stop_after_restart(self, approval_ids: list[str]) -> None:
        # The cycle of an interrupted lease may still run, with nobody left to stop it.
        frame = self._frames.frame("", "", "", self._safety.latest, CellMode.AUTO)
        try:
            result = await asyncio.wait_for(self._port.execute(CommandKind.STOP, frame), 5.0)
            outcome, detail = result.outcome.value, result.detail
        except Exception as err:
            outcome, detail = "failed", f"the stop could not be sent: {err!r}"
        log.warning("approval service restarted while a lease ran; stop: %s (%s)", outcome, detail)
        try:
            await self._record(
                AuditEntryDraft(
                    action="approval.restart_stop",
                    result=outcome,
                    parameters={"detail": detail, "interrupted": approval_ids},
                    cell_mode=self._safety.latest.mode.value,
                    safety_revision=self._safety.latest.revision,
                )
            )
        except Exception as err:
            log.error("ledger entry approval.restart_stop failed: %s", err)

    # -- asking ----------------------------------------------------------------------------

    def _check_request(self, request: ApprovalRequest) -> str:
        """Why a request cannot be accepted, or ""."""
        policy = self._policies.get(request.action)
        if policy is None or not policy.executable:
            return f"{request.action.value} cannot be approved and executed by this version"
        if request.action is ApprovalAction.FAULT_RESET:
            if request.program or request.runs != 1:
                return "a fault reset names no program and runs once (program 0, runs 1)"
        elif request.program not in self._programs:
            known = ", ".join(str(p) for p in sorted(self._programs))
            return f"program {request.program} is not one of this cell's programs ({known})"
        elif not 1 <= request.runs <= MAX_RUNS:
            return f"runs must be 1..{MAX_RUNS}, got {request.runs}"
        if request.via not in VIAS:
            return f"via must be one of {', '.join(sorted(VIAS))}, got {request.via!r}"
        requester = request.requester
        texts = (request.job_order_id, requester.service, requester.person, requester.terminal)
        if any(len(text) > MAX_TEXT for text in texts):
            return f"job order id, service, person and terminal: at most {MAX_TEXT} characters"
        if not requester.person:
            return "the request names no person (requester.person)"
        roles = self._identity.roles_of(requester.person)
        if roles is None:
            return f"{requester.person!r} is not a known, enabled user"
        if not roles & ASK_ROLES:
            shown = ", ".join(sorted(role.value for role in roles))
            return f"{requester.person} ({shown}) may not ask for approval"
        return ""

    async def ask(self, request: ApprovalRequest) -> AskOutcome:
        """Check a request and record it; every request, refused or not, goes to the ledger."""
        requester = dataclasses.replace(
            request.requester, person=normalize_user_name(request.requester.person)
        )
        request = dataclasses.replace(request, requester=requester)
        why_not = self._check_request(request) or self._request_precondition(request.action)
        if why_not:
            self._counts["refused"] += 1
            await self._audit_quietly(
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
        async with self._lock:
            try:
                await self._audit("approval.request", "accepted", record, request)
            except Exception as err:
                log.error("request refused: the ledger did not take it (%s)", err)
                return AskOutcome(False, LEDGER_DOWN)
            self._store.insert(record)
        self._counts["asked"] += 1
        self._new_request.set()
        await self._notify()
        ticket = _Ticket(self, record.approval_id)
        return AskOutcome(True, "waiting for approval", record.approval_id, ticket)

    async def ticket(self, approval_id: str) -> _Ticket | None:
        """A ticket for an existing request."""
        return _Ticket(self, approval_id) if self._store.get(approval_id) is not None else None

    async def wait_for_lease(self, approval_id: str) -> LeaseOffer:
        """Wait until the request is decided; the lease when it was approved."""
        async with self._changed:
            await self._changed.wait_for(lambda: self._decided(approval_id))
        record = self._store.get(approval_id)
        if record is None:
            return LeaseOffer(False, f"no approval request {approval_id!r}")
        lease = self._registry.for_approval(approval_id)
        if record.state in (ApprovalState.APPROVED, ApprovalState.EXECUTING) and lease is not None:
            lease.handed_out()
            return LeaseOffer(True, f"approved by {record.decided_by}", lease)
        return LeaseOffer(False, self._not_granted_text(record))

    def _decided(self, approval_id: str) -> bool:
        record = self._store.get(approval_id)
        return record is None or record.state.decided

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
        async with self._lock:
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
            await self._audit_quietly(
                "approval.cancel",
                "cancelled",
                cancelled,
                cancelled.request,
                extra={"previous_state": record.state.value},
            )
            lease = self._registry.for_approval(approval_id)
        await self._notify()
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
        person = normalize_user_name(signature.username)[:MAX_TEXT]
        meaning = signature.meaning.strip().lower()
        comment = signature.comment.strip()
        terminal = signature.terminal[:MAX_TEXT]

        async def refuse(code: str, text: str, record: ApprovalRecord | None) -> Decision:
            await self._audit_quietly(
                "approval.sign_refused",
                code,
                record,
                record.request if record else None,
                person=person,
                extra={
                    "reason": code,
                    "detail": text,
                    "meaning": meaning,
                    "terminal": terminal,
                    "approval_id": approval_id[:MAX_TEXT],
                },
            )
            return Decision(False, text, record)

        record = self._store.get(approval_id)
        if record is None:
            return await refuse("unknown_request", f"no approval request {approval_id!r}", None)
        if meaning not in ("approve", "reject"):
            return await refuse("bad_meaning", "the meaning must be approve or reject", record)
        if meaning == "reject" and not comment:
            return await refuse("comment_required", "a comment is required to reject", record)
        if len(comment) > MAX_COMMENT:
            return await refuse(
                "comment_too_long", f"the comment is limited to {MAX_COMMENT} characters", record
            )
        auth = await self._identity.authenticate(
            signature.username, signature.password, use=CredentialUse.SIGNATURE
        )
        if not auth.ok:
            return await refuse(auth.failure.value, auth.reason, record)
        if not auth.roles & SIGN_ROLES:
            shown = ", ".join(sorted(role.value for role in auth.roles))
            return await refuse(
                "role",
                f"{person} ({shown}) may not sign approvals: that needs the operator, "
                "supervisor or admin role",
                record,
            )
        async with self._lock:
            record = self._store.get(approval_id)
            assert record is not None  # requests are never deleted
            if record.state is not ApprovalState.PENDING:
                return await refuse(
                    "not_pending", f"the request is {record.state.value}, not pending", record
                )
            now_ns = self._clock.wall_ns()
            if now_ns >= record.expires_at_ns:
                expired = await self._expire(record)
                return await refuse(
                    "expired",
                    f"the request expired at {_clock_text(record.expires_at_ns)}; ask again",
                    expired or record,
                )
            if meaning == "approve":
                policy = self._policies[record.request.action]
                if (
                    policy.four_eyes
                    and person == record.request.requester.person
                    and not auth.roles & policy.self_approval_roles
                ):
                    return await refuse(
                        "four_eyes",
                        f"four-eyes: {person} asked for this, so another person must approve it",
                        record,
                    )
                why_not = self._precondition(record.request.action)
                if why_not:
                    return await refuse(
                        "precondition",
                        f"not approved: {why_not}; the request stays pending",
                        record,
                    )
            decided = dataclasses.replace(
                record,
                state=ApprovalState.APPROVED if meaning == "approve" else ApprovalState.REJECTED,
                decided_by=person,
                decided_at_ns=now_ns,
                meaning=meaning,
                comment=comment,
                decided_terminal=terminal,
            )
            action = "approval.approve" if meaning == "approve" else "approval.reject"
            try:
                await self._audit(
                    action,
                    decided.state.value,
                    decided,
                    decided.request,
                    person=person,
                    extra={"comment": comment, "terminal": terminal, "meaning": meaning},
                )
            except Exception as err:
                log.error("signature refused: the ledger did not take it (%s)", err)
                return Decision(False, LEDGER_DOWN, record)
            stored = self._store.transition(
                approval_id,
                [ApprovalState.PENDING],
                decided.state,
                decided_by=person,
                decided_at_ns=now_ns,
                meaning=meaning,
                comment=comment,
                decided_terminal=terminal,
            )
            assert stored is not None  # the lock is held and the state was pending
            reset = False
            if stored.state is ApprovalState.APPROVED:
                reset = stored.request.action is ApprovalAction.FAULT_RESET
                if not reset:
                    self._mint(stored, person, terminal)
                self._counts["approved"] += 1
            else:
                self._counts["rejected"] += 1
        await self._notify()
        if reset:
            outcome = await self._reset_fault(stored, person, terminal)
            settled = self._store.get(approval_id) or stored
            return Decision(True, f"{stored.state.value}; fault reset {outcome}", settled)
        return Decision(True, stored.state.value, stored)

    def _request_precondition(self, action: ApprovalAction) -> str:
        """Why the cell cannot take a request for `action` now, or "" (checked again at
        signing and at execution). A run is asked for only once safety is ok (the jobs
        service waits for that), so only the alarms are checked here for one."""
        if action is ApprovalAction.FAULT_RESET:
            return fault_reset_precondition(
                self._safety.latest, self._status.latest, self._alarms.latest
            )
        return alarm_precondition(self._alarms.latest)

    def _precondition(self, action: ApprovalAction) -> str:
        """Why the cell is not ready for `action` now (at signing), or ""."""
        safety, status, alarms = self._safety.latest, self._status.latest, self._alarms.latest
        if action is not ApprovalAction.FAULT_RESET:
            return cell_precondition(safety, status, alarms)
        return fault_reset_precondition(safety, status, alarms)

    async def _reset_fault(self, record: ApprovalRecord, approver: str, terminal: str) -> str:
        """Execute a signed robot fault reset once: durably executing first, then FAULT_RESET."""
        approval_id = record.approval_id
        why_not = await self.begin_execution(approval_id)
        if why_not:
            return f"not sent: {why_not}"
        why_not = fault_reset_precondition(
            self._safety.latest, self._status.latest, self._alarms.latest
        )
        if why_not:
            result = CommandResult(CommandOutcome.REJECTED_NOT_READY, f"not sent: {why_not}")
        else:
            frame = self._frames.frame(
                approver, terminal, approval_id, self._safety.latest, CellMode.AUTO
            )
            try:
                result = await asyncio.wait_for(
                    self._port.execute(CommandKind.FAULT_RESET, frame),
                    self._lease_policy.frame_deadline_s + 1.0,
                )
            except Exception as err:  # the gateway died or hung mid-call: its fate is unknown
                result = CommandResult(
                    CommandOutcome.LINK_DOWN, f"the PLC gateway could not be reached: {err!r}"
                )
        await self.end_execution(
            approval_id,
            started=True,
            succeeded=result.accepted,
            cancelled=False,
            reason=result.detail or result.outcome.value,
        )
        await self._audit_quietly(
            "approval.fault_reset",
            result.outcome.value,
            self._store.get(approval_id) or record,
            record.request,
            person=approver,
            extra={"detail": result.detail, "terminal": terminal},
        )
        return result.outcome.value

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
            execution=self,
            policy=self._lease_policy,
            timing=self._timings.get(record.request.program),
            alarms=self._alarms,
        )
        self._registry.add(lease)
        return lease

    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on the signature of a supervisor, an admin or its approver."""
        person = normalize_user_name(signature.username)[:MAX_TEXT]
        lease = self._registry.get(lease_id)
        refusal = ""
        if lease is None or not lease.alive:
            refusal = f"no lease in force with id {lease_id!r}"
        else:
            auth = await self._identity.authenticate(
                signature.username, signature.password, use=CredentialUse.REVOCATION
            )
            if not auth.ok:
                refusal = auth.reason
            elif not auth.roles & REVOKE_ROLES and person != lease.info().approver:
                refusal = (
                    f"{person} may not revoke this lease: a supervisor, an admin or its "
                    "approver may"
                )
        safety = self._safety.latest
        base: dict[str, object] = {
            "lease_id": lease_id[:MAX_TEXT],
            "comment": signature.comment[:MAX_COMMENT],
            "terminal": signature.terminal[:MAX_TEXT],
        }
        if refusal or lease is None:
            await self._audit_entry_quietly(
                "approval.lease_revoke_refused", "refused", person, base | {"reason": refusal}, ""
            )
            return False, refusal
        # Withholding permission never waits for the ledger: revoke first, record after.
        result = await lease.revoke(person, signature.comment.strip())
        await self._audit_entry_quietly(
            "approval.lease_revoke",
            result.outcome.value,
            person,
            base | {"stop_detail": result.detail},
            lease.approval_id,
            safety,
        )
        return True, f"lease revoked; {result.detail}"

    # -- the state machine, as leases drive it -----------------------------------------------

    async def begin_execution(self, approval_id: str) -> str:
        """Approved -> executing, durably, before the first command; "" or why not."""
        async with self._lock:
            moved = self._store.transition(
                approval_id, [ApprovalState.APPROVED], ApprovalState.EXECUTING
            )
            if moved is None:
                current = self._store.get(approval_id)
                state = current.state.value if current else "unknown"
                return f"the approval is {state}, not approved"
        await self._notify()
        return ""

    async def end_execution(
        self, approval_id: str, *, started: bool, succeeded: bool, cancelled: bool, reason: str
    ) -> None:
        """Settle an approval when its lease ends: executed, failed or cancelled."""
        if started:
            source, target = (
                ApprovalState.EXECUTING,
                (ApprovalState.EXECUTED if succeeded else ApprovalState.FAILED),
            )
        else:
            source = ApprovalState.APPROVED
            target = ApprovalState.CANCELLED if cancelled else ApprovalState.FAILED
        async with self._lock:
            settled = self._store.transition(approval_id, [source], target, reason=reason)
            if settled is not None:
                await self._audit_quietly(
                    f"approval.{target.value}",
                    target.value,
                    settled,
                    settled.request,
                    person=settled.decided_by,
                    extra={"reason": reason},
                )
        await self._notify()

    # -- expiry ----------------------------------------------------------------------------

    async def _expire(self, record: ApprovalRecord) -> ApprovalRecord | None:
        expired = self._store.transition(
            record.approval_id,
            [ApprovalState.PENDING],
            ApprovalState.EXPIRED,
            reason=f"not signed before {_clock_text(record.expires_at_ns)}",
        )
        if expired is not None:
            self._counts["expired"] += 1
            await self._audit_quietly("approval.expired", "expired", expired, expired.request)
            await self._notify()
        return expired

    async def expire_due(self) -> int:
        """Expire every pending request whose time is up; how many."""
        now_ns = self._clock.wall_ns()
        count = 0
        async with self._lock:
            for record in self._store.in_states([ApprovalState.PENDING]):
                if now_ns >= record.expires_at_ns and await self._expire(record) is not None:
                    count += 1
        return count

    async def _expire_forever(self) -> None:
        while True:
            await self.expire_due()
            next_ns = self._store.next_expiry_ns()
            delay_s = _EXPIRY_RECHECK_S
            if next_ns is not None:
                delay_s = min(delay_s, max(0.0, (next_ns - self._clock.wall_ns()) / 1e9))
            self._new_request.clear()
            sleeper = asyncio.ensure_future(self._clock.sleep(delay_s))
            poked = asyncio.ensure_future(self._new_request.wait())
            try:
                await asyncio.wait([sleeper, poked], return_when="FIRST_COMPLETED")
            finally:
                sleeper.cancel()
                poked.cancel()

    # -- helpers ---------------------------------------------------------------------------

    async def _notify(self) -> None:
        async with self._changed:
            self._changed.notify_all()

    async def _audit(
        self,
        action: str,
        result: str,
        record: ApprovalRecord | None,
        request: ApprovalRequest | None,
        *,
        person: str | None = None,
        extra: dict[str, object] | None = None,
    ) -> int:
        parameters: dict[str, Any] = {}
        if request is not None:
            parameters = {
                "action": request.action.value,
                "job_order_id": request.job_order_id,
                "program": request.program,
                "runs": request.runs,
                "via": request.via,
                "requester_service": request.requester.service,
                "requester_terminal": request.requester.terminal,
            }
        if record is not None:
            parameters["state"] = record.state.value
            parameters["safety_ok_then"] = record.safety_then.ok
            parameters["robot_mode_then"] = record.robot_mode_then.value
        safety = self._safety.latest
        if person is None:
            person = request.requester.person if request is not None else ""
        return await self._record(
            AuditEntryDraft(
                action=action,
                result=result,
                person=person,
                parameters=parameters | (extra or {}),
                cell_mode=safety.mode.value,
                safety_revision=safety.revision,
                approval_id=record.approval_id if record else "",
            )
        )

    async def _audit_quietly(self, *args: Any, **kwargs: Any) -> None:
        try:
            await self._audit(*args, **kwargs)
        except Exception as err:
            log.error("ledger entry %s failed: %s", args[0], err)

    async def _audit_entry_quietly(
        self,
        action: str,
        result: str,
        person: str,
        parameters: dict[str, object],
        approval_id: str,
        safety: SafetySnapshot | None = None,
    ) -> None:
        safety = safety or self._safety.latest
        try:
            await self._record(
                AuditEntryDraft(
                    action=action,
                    result=result,
                    person=person,
                    parameters=parameters,
                    cell_mode=safety.mode.value,
                    safety_revision=safety.revision,
                    approval_id=approval_id,
                )
            )
        except Exception as err:
            log.error("ledger entry %s failed: %s", action, err)
