"""Signatures at the desk: deciding a request, and revoking a lease.

A signature is verified here, against the identity store, whatever the relaying web page claims:
the password (for its use, so failures at signing and at revoking are limited apart), the
signer's role, the four-eyes policy of the action, the request's state and expiry, and for an
approval the cell's state now (safety ok, mode auto, remote commands enabled, robot not faulted).
Every refusal goes to the ledger with its reason. An approval mints a CycleLease, or executes a
fault reset; a revocation ends the lease first and records it after.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping

from cell._alarmcaps import ActiveAlarms
from cell._approvaltypes import (
    ApprovalAction,
    ApprovalRecord,
    ApprovalRequest,
    ApprovalState,
    Decision,
    Signature,
)
from cell._clock import Clock
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._types import CellStatus, SafetySnapshot
from cell.approval._accounts import normalize_user_name
from cell.approval._approvalaudit import ApprovalAudit
from cell.approval._approvalpolicy import (
    MAX_COMMENT,
    MAX_TEXT,
    REVOKE_ROLES,
    SIGN_ROLES,
    SIGNED_COMMANDS,
    ActionPolicy,
)
from cell.approval._approvalstates import ApprovalStates, clock_text
from cell.approval._drivechecks import DRIVE_COMMAND
from cell.approval._drivecommands import DriveCommands
from cell.approval._faultreset import FaultReset
from cell.approval._identity import LEDGER_DOWN, IdentityService
from cell.approval._leases import CycleLease
from cell.approval._passwordlimits import CredentialUse
from cell.approval._preconditions import signing_precondition
from cell.approval._store import ApprovalStore

log = logging.getLogger(__name__)


class Signing:
    """Verifies the signatures given at the desk and acts on them."""

    def __init__(
        self,
        *,
        store: ApprovalStore,
        identity: IdentityService,
        states: ApprovalStates,
        clock: Clock,
        policies: Mapping[ApprovalAction, ActionPolicy],
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        alarms: Feed[ActiveAlarms | None],
        audit: ApprovalAudit,
        mint: Callable[[ApprovalRecord, str, str], CycleLease],
        fault_reset: FaultReset,
        drive_commands: DriveCommands,
        drives: Feed[DriveBoard] | None = None,
    ) -> None:
        self._store = store
        self._identity = identity
        self._states = states
        self._clock = clock
        self._policies = policies
        self._safety = safety
        self._status = status
        self._alarms = alarms
        self._audit = audit
        # Mints the lease of an approval (approver, terminal); called holding the states' lock.
        self._mint = mint
        self._fault_reset = fault_reset
        self._drive_commands = drive_commands
        self._drives = drives

    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Verify a signature and decide the request, or say why not (and ledger the refusal)."""
        person = normalize_user_name(signature.username)[:MAX_TEXT]
        meaning = signature.meaning.strip().lower()
        comment = signature.comment.strip()
        terminal = signature.terminal[:MAX_TEXT]

        async def refuse(code: str, text: str, record: ApprovalRecord | None) -> Decision:
            await self._audit.entry_quietly(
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
                    "signed_via": signature.via,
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
        async with self._states.lock:
            record = self._store.get(approval_id)
            assert record is not None  # requests are never deleted
            if record.state is not ApprovalState.PENDING:
                return await refuse(
                    "not_pending", f"the request is {record.state.value}, not pending", record
                )
            now_ns = self._clock.wall_ns()
            if now_ns >= record.expires_at_ns:
                expired = await self._states.expire(record)
                return await refuse(
                    "expired",
                    f"the request expired at {clock_text(record.expires_at_ns)}; ask again",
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
                why_not = self._precondition(record.request)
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
                await self._audit.entry(
                    action,
                    decided.state.value,
                    decided,
                    decided.request,
                    person=person,
                    extra={
                        "comment": comment,
                        "terminal": terminal,
                        "meaning": meaning,
                        "signed_via": signature.via,
                    },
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
            command = False
            if stored.state is ApprovalState.APPROVED:
                command = stored.request.action in SIGNED_COMMANDS
                if not command:
                    self._mint(stored, person, terminal)
                self._states.counts["approved"] += 1
            else:
                self._states.counts["rejected"] += 1
        await self._states.notify()
        if command and stored.request.action is ApprovalAction.FAULT_RESET:
            outcome = await self._fault_reset.execute(stored, person, terminal)
            settled = self._store.get(approval_id) or stored
            return Decision(True, f"{stored.state.value}; fault reset {outcome}", settled)
        if command:
            outcome = await self._drive_commands.execute(stored, person, terminal)
            settled = self._store.get(approval_id) or stored
            words = f"drive {stored.request.drive} {DRIVE_COMMAND[stored.request.action].value}"
            return Decision(True, f"{stored.state.value}; {words} {outcome}", settled)
        return Decision(True, stored.state.value, stored)

    def _precondition(self, request: ApprovalRequest) -> str:
        """Why the cell is not ready for the request's action now (at signing), or ""."""
        if request.action.drive_action:
            return self._drive_commands.precondition(request)
        safety, status, alarms = self._safety.latest, self._status.latest, self._alarms.latest
        drives = self._drives.latest if self._drives is not None else None
        return signing_precondition(request.action, safety, status, alarms, drives)

    async def revoke_lease(
        self, lease_id: str, lease: CycleLease | None, signature: Signature
    ) -> tuple[bool, str]:
        """End a lease (`lease`, found by `lease_id`) on the signature of a supervisor, an admin
        or its approver."""
        person = normalize_user_name(signature.username)[:MAX_TEXT]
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
            "signed_via": signature.via,
        }
        if refusal or lease is None:
            await self._audit.plain_entry_quietly(
                "approval.lease_revoke_refused", "refused", person, base | {"reason": refusal}, ""
            )
            return False, refusal
        # Withholding permission never waits for the ledger: revoke first, record after.
        result = await lease.revoke(person, signature.comment.strip())
        await self._audit.plain_entry_quietly(
            "approval.lease_revoke",
            result.outcome.value,
            person,
            base | {"stop_detail": result.detail},
            lease.approval_id,
            safety,
        )
        return True, f"lease revoked; {result.detail}"
