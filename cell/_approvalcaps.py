"""Typed facades over the approval and identity capabilities: both sides, frozen values only.

Servers adapt plain Python handlers (the approval service's logic, or a test's fake) to the
capabilities of `approval.capnp` and `identity.capnp`; clients wrap a capability and return the
value types of `cell._approvaltypes`. Expected outcomes (refused, wrong password, four-eyes,
expired) travel as values; an exception here means the service failed, and reaches a client
as a `CapabilityError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._approvaltypes import (
    AdminRefusal,
    AdminResult,
    ApprovalAction,
    ApprovalRecord,
    ApprovalRequest,
    ApprovalState,
    Decision,
    LeaseInfo,
    LeaseState,
    LoginResult,
    PendingApprovals,
    Role,
    Session,
    Signature,
    UserInfo,
    UserListing,
)
from cell._errors import rpc_call
from cell._types import CommandResult, RobotMode

# ----------------------------------------------------------------------------- wire mapping


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part.capitalize() for part in rest)


_ACTION_TO_WIRE = {action: _camel(action.value) for action in ApprovalAction}
_STATE_TO_WIRE = {state: _camel(state.value) for state in ApprovalState}
_ROLE_TO_WIRE = {role: role.value for role in Role}
_ROBOT_MODE_TO_WIRE = {mode: _camel(mode.value) for mode in RobotMode}
_ACTION_FROM_WIRE = {name: action for action, name in _ACTION_TO_WIRE.items()}
_STATE_FROM_WIRE = {name: state for state, name in _STATE_TO_WIRE.items()}
_ROLE_FROM_WIRE = {name: role for role, name in _ROLE_TO_WIRE.items()}
_ROBOT_MODE_FROM_WIRE = {name: mode for mode, name in _ROBOT_MODE_TO_WIRE.items()}
_REFUSAL_TO_WIRE = {refusal: _camel(refusal.value) for refusal in AdminRefusal}
_REFUSAL_FROM_WIRE = {name: refusal for refusal, name in _REFUSAL_TO_WIRE.items()}


def request_to_wire(request: ApprovalRequest, msg: Any) -> None:
    """Fill an ApprovalRequest struct in place."""
    msg.action = _ACTION_TO_WIRE[request.action]
    msg.jobOrderId = request.job_order_id
    msg.program = request.program
    msg.runs = request.runs
    wire.actor_to_wire(request.requester, msg.requester)
    msg.via = request.via


def request_from_wire(msg: Any) -> ApprovalRequest:
    """Read an ApprovalRequest struct."""
    return ApprovalRequest(
        action=_ACTION_FROM_WIRE[str(msg.action)],
        job_order_id=str(msg.jobOrderId),
        program=int(msg.program),
        runs=int(msg.runs),
        requester=wire.actor_from_wire(msg.requester),
        via=str(msg.via),
    )


def record_to_wire(record: ApprovalRecord, msg: Any) -> None:
    """Fill an ApprovalRecord struct in place."""
    msg.id = record.approval_id
    request_to_wire(record.request, msg.request)
    msg.state = _STATE_TO_WIRE[record.state]
    msg.requestedAtNs = record.requested_at_ns
    msg.expiresAtNs = record.expires_at_ns
    msg.safetyThen = wire.safety_to_wire(record.safety_then)
    msg.robotModeThen = _ROBOT_MODE_TO_WIRE[record.robot_mode_then]
    msg.decidedBy = record.decided_by
    msg.decidedAtNs = record.decided_at_ns
    msg.meaning = record.meaning
    msg.comment = record.comment
    msg.reason = record.reason
    msg.decidedTerminal = record.decided_terminal


def record_from_wire(msg: Any) -> ApprovalRecord:
    """Read an ApprovalRecord struct."""
    return ApprovalRecord(
        approval_id=str(msg.id),
        request=request_from_wire(msg.request),
        state=_STATE_FROM_WIRE[str(msg.state)],
        requested_at_ns=int(msg.requestedAtNs),
        expires_at_ns=int(msg.expiresAtNs),
        safety_then=wire.safety_from_wire(msg.safetyThen),
        decided_by=str(msg.decidedBy),
        decided_at_ns=int(msg.decidedAtNs),
        meaning=str(msg.meaning),
        comment=str(msg.comment),
        reason=str(msg.reason),
        robot_mode_then=_ROBOT_MODE_FROM_WIRE.get(str(msg.robotModeThen), RobotMode.DISCONNECTED),
        decided_terminal=str(msg.decidedTerminal),
    )


def signature_to_wire(signature: Signature, msg: Any) -> None:
    """Fill a Signature struct in place."""
    msg.username = signature.username
    msg.password = signature.password
    msg.meaning = signature.meaning
    msg.comment = signature.comment
    msg.terminal = signature.terminal


def signature_from_wire(msg: Any) -> Signature:
    """Read a Signature struct."""
    return Signature(
        username=str(msg.username),
        password=str(msg.password),
        meaning=str(msg.meaning),
        comment=str(msg.comment),
        terminal=str(msg.terminal),
    )


def decision_to_wire(decision: Decision, msg: Any) -> None:
    """Fill a Decision struct in place."""
    msg.accepted = decision.accepted
    msg.reason = decision.reason
    if decision.record is not None:
        record_to_wire(decision.record, msg.record)


def decision_from_wire(msg: Any) -> Decision:
    """Read a Decision struct."""
    record = record_from_wire(msg.record) if msg._has("record") else None
    return Decision(accepted=bool(msg.accepted), reason=str(msg.reason), record=record)


def lease_info_to_wire(info: LeaseInfo, msg: Any) -> None:
    """Fill a LeaseInfo struct in place."""
    msg.id = info.lease_id
    msg.approvalId = info.approval_id
    msg.program = info.program
    msg.cyclesAllowed = info.cycles_allowed
    msg.expiresAtNs = info.expires_at_ns
    msg.holder = info.holder
    msg.approver = info.approver
    msg.cyclesDone = info.cycles_done
    msg.started = info.started
    msg.held = info.held


def lease_info_from_wire(msg: Any) -> LeaseInfo:
    """Read a LeaseInfo struct."""
    return LeaseInfo(
        lease_id=str(msg.id),
        approval_id=str(msg.approvalId),
        program=int(msg.program),
        cycles_allowed=int(msg.cyclesAllowed),
        expires_at_ns=int(msg.expiresAtNs),
        holder=str(msg.holder),
        approver=str(msg.approver),
        cycles_done=int(msg.cyclesDone),
        started=bool(msg.started),
        held=bool(msg.held),
    )


def lease_state_to_wire(state: LeaseState, msg: Any) -> None:
    """Fill a LeaseState struct in place."""
    msg.alive = state.alive
    msg.reason = state.reason
    msg.cyclesAllowed = state.cycles_allowed
    msg.expiresAtNs = state.expires_at_ns
    msg.cyclesDone = state.cycles_done
    msg.started = state.started
    msg.leaseId = state.lease_id
    msg.approvalId = state.approval_id


def lease_state_from_wire(msg: Any) -> LeaseState:
    """Read a LeaseState struct."""
    return LeaseState(
        alive=bool(msg.alive),
        reason=str(msg.reason),
        cycles_allowed=int(msg.cyclesAllowed),
        expires_at_ns=int(msg.expiresAtNs),
        cycles_done=int(msg.cyclesDone),
        started=bool(msg.started),
        lease_id=str(msg.leaseId),
        approval_id=str(msg.approvalId),
    )


def session_to_wire(session: Session, msg: Any) -> None:
    """Fill a Session struct in place."""
    msg.username = session.username
    msg.roles = [_ROLE_TO_WIRE[role] for role in sorted(session.roles, key=lambda r: r.value)]
    msg.token = session.token
    msg.expiresAtNs = session.expires_at_ns


def session_from_wire(msg: Any) -> Session:
    """Read a Session struct; a role this side does not know is dropped, never widened."""
    roles = frozenset(
        _ROLE_FROM_WIRE[str(name)] for name in msg.roles if str(name) in _ROLE_FROM_WIRE
    )
    return Session(
        username=str(msg.username),
        roles=roles,
        token=str(msg.token),
        expires_at_ns=int(msg.expiresAtNs),
    )


def login_result_to_wire(result: LoginResult, msg: Any) -> None:
    """Fill a LoginResult struct in place."""
    msg.ok = result.ok
    msg.reason = result.reason
    if result.session is not None:
        session_to_wire(result.session, msg.session)


def login_result_from_wire(msg: Any) -> LoginResult:
    """Read a LoginResult struct."""
    session = session_from_wire(msg.session) if msg._has("session") else None
    ok = bool(msg.ok) and session is not None
    return LoginResult(ok=ok, reason=str(msg.reason), session=session)


def roles_to_wire(roles: frozenset[Role]) -> list[str]:
    """A set of roles as a wire list, in a stable order."""
    return [_ROLE_TO_WIRE[role] for role in sorted(roles, key=lambda r: r.value)]


def roles_from_wire(names: Any) -> frozenset[Role]:
    """A wire list of roles; a role this side does not know is dropped, never widened."""
    return frozenset(_ROLE_FROM_WIRE[str(n)] for n in names if str(n) in _ROLE_FROM_WIRE)


def user_to_wire(user: UserInfo, msg: Any) -> None:
    """Fill a UserRecord struct in place."""
    msg.username = user.username
    msg.roles = roles_to_wire(user.roles)
    msg.disabled = bool(user.disabled)
    msg.createdAtNs = user.created_at_ns
    msg.updatedAtNs = user.updated_at_ns


def user_from_wire(msg: Any) -> UserInfo:
    """Read a UserRecord struct."""
    return UserInfo(
        username=str(msg.username),
        roles=roles_from_wire(msg.roles),
        disabled=bool(msg.disabled),
        created_at_ns=int(msg.createdAtNs),
        updated_at_ns=int(msg.updatedAtNs),
    )


def admin_result_to_wire(result: AdminResult, msg: Any) -> None:
    """Fill an AdminResult struct in place."""
    msg.done = result.done
    msg.refusal = "none" if result.refusal is None else _REFUSAL_TO_WIRE[result.refusal]
    msg.reason = result.reason
    msg.field = result.field
    if result.user is not None:
        user_to_wire(result.user, msg.init("user"))
    msg.sessionsEnded = max(0, min(result.sessions_ended, 0xFFFFFFFF))


def admin_result_from_wire(msg: Any) -> AdminResult:
    """Read an AdminResult struct; a refusal this side does not know still reads as refused."""
    done = bool(msg.done)
    refusal = _REFUSAL_FROM_WIRE.get(str(msg.refusal))
    if not done and refusal is None:
        refusal = AdminRefusal.NOT_ADMIN
    return AdminResult(
        done=done,
        reason=str(msg.reason),
        refusal=None if done else refusal,
        field=str(msg.field),
        user=user_from_wire(msg.user) if msg._has("user") else None,
        sessions_ended=int(msg.sessionsEnded),
    )


# ----------------------------------------------------------------------------- server side


class LeaseHandler(Protocol):
    """What a CycleLease server delegates to: one lease of the approval service."""

    async def run(self) -> CommandResult:
        """Select the program and start it, at most once."""
        ...

    async def hold(self) -> CommandResult:
        """Hold the running cycle."""
        ...

    async def resume(self) -> CommandResult:
        """Resume a held cycle."""
        ...

    async def finish(self) -> CommandResult:
        """Stop the cycle and end the lease."""
        ...

    async def keep_alive(self) -> bool:
        """The holder is alive; False once the lease is dead."""
        ...

    async def state(self) -> LeaseState:
        """Whether the lease still grants anything."""
        ...


@dataclass(frozen=True)
class LeaseOffer:
    """The server side of a ticket's answer: a lease handler when granted, or the reason."""

    granted: bool
    reason: str
    lease: LeaseHandler | None = None


class TicketHandler(Protocol):
    """What an ApprovalTicket server delegates to: one request, followed by its requester."""

    async def status(self) -> ApprovalRecord:
        """The request as it stands."""
        ...

    async def lease(self) -> LeaseOffer:
        """Wait until the request is decided; the lease when approved."""
        ...

    async def cancel(self) -> None:
        """Withdraw the request."""
        ...


@dataclass(frozen=True)
class AskOutcome:
    """The server side of an answer to `ask`."""

    accepted: bool
    reason: str
    approval_id: str = ""
    ticket: TicketHandler | None = None


class ApprovalRequestsHandler(Protocol):
    """What an ApprovalRequests server delegates to."""

    async def ask(self, request: ApprovalRequest) -> AskOutcome:
        """Check and record a request."""
        ...

    async def ticket(self, approval_id: str) -> TicketHandler | None:
        """A ticket for an existing request; None when there is none."""
        ...


class ApprovalDeskHandler(Protocol):
    """What an ApprovalDesk server delegates to."""

    async def pending(self) -> PendingApprovals:
        """The requests waiting for a signature, and the safety state now."""
        ...

    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request in any state; None when there is none."""
        ...

    async def history(self, limit: int) -> list[ApprovalRecord]:
        """The newest requests in any state, newest first."""
        ...

    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Verify the signature and decide the request, or say why not."""
        ...

    async def leases(self) -> list[LeaseInfo]:
        """The leases in force."""
        ...

    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on a person's signature."""
        ...


class IdentityHandler(Protocol):
    """What an Identity server delegates to."""

    async def login(self, username: str, password: str, terminal: str) -> LoginResult:
        """Verify credentials and open a session."""
        ...

    async def check(self, token: str, touch: bool = True) -> Session | None:
        """The session behind a token (refreshed when `touch`); None when not valid."""
        ...

    async def logout(self, token: str) -> None:
        """End a session."""
        ...

    async def account_roles(self, username: str) -> frozenset[Role]:
        """The roles of an enabled account; empty for an unknown or disabled one."""
        ...


class UserAdminHandler(Protocol):
    """What a UserAdmin server delegates to; each call verifies the admin's session itself."""

    async def list_users(self, admin_token: str) -> UserListing:
        """Every user, by name."""
        ...

    async def add_user(
        self, admin_token: str, username: str, roles: frozenset[Role], password: str
    ) -> AdminResult:
        """Create a user."""
        ...

    async def reset_password(self, admin_token: str, username: str, password: str) -> AdminResult:
        """Set a new password; the user's sessions end."""
        ...

    async def disable(self, admin_token: str, username: str) -> AdminResult:
        """Disable a user; their sessions end."""
        ...

    async def enable(self, admin_token: str, username: str) -> AdminResult:
        """Enable a user."""
        ...

    async def set_roles(
        self, admin_token: str, username: str, roles: frozenset[Role]
    ) -> AdminResult:
        """Replace a user's roles."""
        ...


class CycleLeaseServer(schema.approval.CycleLease.Server):  # type: ignore[misc]
    """Serves one lease handler as a CycleLease capability."""

    def __init__(self, lease: LeaseHandler) -> None:
        self._lease = lease

    async def run(self, _context: Any, **_: Any) -> None:
        """Select and start, once."""
        wire.result_to_wire(await self._lease.run(), _context.results.init("result"))

    async def hold(self, _context: Any, **_: Any) -> None:
        """Hold the cycle."""
        wire.result_to_wire(await self._lease.hold(), _context.results.init("result"))

    async def resume(self, _context: Any, **_: Any) -> None:
        """Resume the cycle."""
        wire.result_to_wire(await self._lease.resume(), _context.results.init("result"))

    async def finish(self, _context: Any, **_: Any) -> None:
        """Stop and end the lease."""
        wire.result_to_wire(await self._lease.finish(), _context.results.init("result"))

    async def keepAlive(self, _context: Any, **_: Any) -> None:
        """The holder is alive."""
        _context.results.alive = await self._lease.keep_alive()

    async def state(self, _context: Any, **_: Any) -> None:
        """The lease's state."""
        lease_state_to_wire(await self._lease.state(), _context.results.init("state"))


class ApprovalTicketServer(schema.approval.ApprovalTicket.Server):  # type: ignore[misc]
    """Serves one ticket handler as an ApprovalTicket capability."""

    def __init__(self, ticket: TicketHandler) -> None:
        self._ticket = ticket

    async def status(self, _context: Any, **_: Any) -> None:
        """The request as it stands."""
        record_to_wire(await self._ticket.status(), _context.results.init("record"))

    async def lease(self, _context: Any, **_: Any) -> None:
        """Wait for the decision."""
        offer = await self._ticket.lease()
        _context.results.granted = offer.granted and offer.lease is not None
        _context.results.reason = offer.reason
        if offer.granted and offer.lease is not None:
            _context.results.lease = CycleLeaseServer(offer.lease)

    async def cancel(self, **_: Any) -> None:
        """Withdraw the request."""
        await self._ticket.cancel()


class ApprovalRequestsServer(schema.approval.ApprovalRequests.Server):  # type: ignore[misc]
    """Serves an ApprovalRequestsHandler as the ApprovalRequests capability."""

    def __init__(self, handler: ApprovalRequestsHandler) -> None:
        self._handler = handler

    async def ask(self, request: Any, _context: Any, **_: Any) -> None:
        """Check and record a request."""
        outcome = await self._handler.ask(request_from_wire(request))
        _context.results.accepted = outcome.accepted
        _context.results.reason = outcome.reason
        _context.results.approvalId = outcome.approval_id
        if outcome.ticket is not None:
            _context.results.ticket = ApprovalTicketServer(outcome.ticket)

    async def ticket(self, approvalId: str, _context: Any, **_: Any) -> None:
        """A fresh ticket for an earlier request."""
        handler = await self._handler.ticket(str(approvalId))
        _context.results.found = handler is not None
        if handler is not None:
            _context.results.ticket = ApprovalTicketServer(handler)


class ApprovalDeskServer(schema.approval.ApprovalDesk.Server):  # type: ignore[misc]
    """Serves an ApprovalDeskHandler as the ApprovalDesk capability."""

    def __init__(self, handler: ApprovalDeskHandler) -> None:
        self._handler = handler

    async def pending(self, _context: Any, **_: Any) -> None:
        """The queue and the safety state now."""
        queue = await self._handler.pending()
        out = _context.results.init("requests", len(queue.records))
        for slot, record in zip(out, queue.records, strict=True):
            record_to_wire(record, slot)
        _context.results.safetyNow = wire.safety_to_wire(queue.safety_now)

    async def get(self, approvalId: str, _context: Any, **_: Any) -> None:
        """One request."""
        record = await self._handler.get(str(approvalId))
        _context.results.found = record is not None
        if record is not None:
            record_to_wire(record, _context.results.init("record"))

    async def history(self, limit: int, _context: Any, **_: Any) -> None:
        """The newest requests."""
        records = await self._handler.history(int(limit))
        out = _context.results.init("records", len(records))
        for slot, record in zip(out, records, strict=True):
            record_to_wire(record, slot)

    async def sign(self, approvalId: str, signature: Any, _context: Any, **_: Any) -> None:
        """Verify and decide."""
        decision = await self._handler.sign(str(approvalId), signature_from_wire(signature))
        decision_to_wire(decision, _context.results.init("decision"))

    async def leases(self, _context: Any, **_: Any) -> None:
        """The leases in force."""
        leases = await self._handler.leases()
        out = _context.results.init("leases", len(leases))
        for slot, info in zip(out, leases, strict=True):
            lease_info_to_wire(info, slot)

    async def revokeLease(self, leaseId: str, signature: Any, _context: Any, **_: Any) -> None:
        """End a lease on a signature."""
        signed = signature_from_wire(signature)
        done, reason = await self._handler.revoke_lease(str(leaseId), signed)
        _context.results.done = done
        _context.results.reason = reason


class IdentityServer(schema.identity.Identity.Server):  # type: ignore[misc]
    """Serves an IdentityHandler as the Identity capability."""

    def __init__(self, handler: IdentityHandler) -> None:
        self._handler = handler

    async def login(
        self, username: str, password: str, terminal: str, _context: Any, **_: Any
    ) -> None:
        """Verify credentials and open a session."""
        result = await self._handler.login(str(username), str(password), str(terminal))
        login_result_to_wire(result, _context.results.init("result"))

    async def check(self, token: str, touch: bool, _context: Any, **_: Any) -> None:
        """The session behind a token."""
        session = await self._handler.check(str(token), bool(touch))
        _context.results.valid = session is not None
        if session is not None:
            session_to_wire(session, _context.results.init("session"))

    async def logout(self, token: str, **_: Any) -> None:
        """End a session."""
        await self._handler.logout(str(token))

    async def accountRoles(self, username: str, _context: Any, **_: Any) -> None:
        """The roles of an enabled account."""
        roles = await self._handler.account_roles(str(username))
        _context.results.roles = roles_to_wire(roles)


class UserAdminServer(schema.identity.UserAdmin.Server):  # type: ignore[misc]
    """Serves a UserAdminHandler as the UserAdmin capability."""

    def __init__(self, handler: UserAdminHandler) -> None:
        self._handler = handler

    async def list(self, adminToken: str, _context: Any, **_: Any) -> None:
        """Every user."""
        listing = await self._handler.list_users(str(adminToken))
        admin_result_to_wire(listing.result, _context.results.init("result"))
        out = _context.results.init("users", len(listing.users))
        for slot, user in zip(out, listing.users, strict=True):
            user_to_wire(user, slot)

    async def add(
        self, adminToken: str, username: str, roles: Any, password: str, _context: Any, **_: Any
    ) -> None:
        """Create a user."""
        result = await self._handler.add_user(
            str(adminToken), str(username), roles_from_wire(roles), str(password)
        )
        admin_result_to_wire(result, _context.results.init("result"))

    async def resetPassword(
        self, adminToken: str, username: str, password: str, _context: Any, **_: Any
    ) -> None:
        """Set a new password."""
        result = await self._handler.reset_password(str(adminToken), str(username), str(password))
        admin_result_to_wire(result, _context.results.init("result"))

    async def disable(self, adminToken: str, username: str, _context: Any, **_: Any) -> None:
        """Disable a user."""
        result = await self._handler.disable(str(adminToken), str(username))
        admin_result_to_wire(result, _context.results.init("result"))

    async def enable(self, adminToken: str, username: str, _context: Any, **_: Any) -> None:
        """Enable a user."""
        result = await self._handler.enable(str(adminToken), str(username))
        admin_result_to_wire(result, _context.results.init("result"))

    async def setRoles(
        self, adminToken: str, username: str, roles: Any, _context: Any, **_: Any
    ) -> None:
        """Replace a user's roles."""
        result = await self._handler.set_roles(
            str(adminToken), str(username), roles_from_wire(roles)
        )
        admin_result_to_wire(result, _context.results.init("result"))


# ----------------------------------------------------------------------------- client side


class CycleLeaseClient:
    """A cycle lease, as its holder sees it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def run(self) -> CommandResult:
        """Select the program and start it; at most once per lease."""
        return wire.result_from_wire((await self._cap.run()).result)

    @rpc_call
    async def hold(self) -> CommandResult:
        """Hold the running cycle."""
        return wire.result_from_wire((await self._cap.hold()).result)

    @rpc_call
    async def resume(self) -> CommandResult:
        """Resume a held cycle."""
        return wire.result_from_wire((await self._cap.resume()).result)

    @rpc_call
    async def finish(self) -> CommandResult:
        """Stop the cycle and end the lease."""
        return wire.result_from_wire((await self._cap.finish()).result)

    @rpc_call
    async def keep_alive(self) -> bool:
        """Tell the service the holder lives (at least every second); False once it is dead."""
        return bool((await self._cap.keepAlive()).alive)

    @rpc_call
    async def state(self) -> LeaseState:
        """Whether the lease still grants anything, and why not."""
        return lease_state_from_wire((await self._cap.state()).state)


@dataclass(frozen=True)
class LeaseGrant:
    """A decided request: granted with a lease, or not with the reason."""

    granted: bool
    reason: str
    lease: CycleLeaseClient | None


class ApprovalTicketClient:
    """One request, as its requester follows it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def status(self) -> ApprovalRecord:
        """The request as it stands."""
        return record_from_wire((await self._cap.status()).record)

    @rpc_call
    async def lease(self) -> LeaseGrant:
        """Wait until the request is decided; the lease when it was approved."""
        response = await self._cap.lease()
        if response.granted:
            return LeaseGrant(True, str(response.reason), CycleLeaseClient(response.lease))
        return LeaseGrant(False, str(response.reason), None)

    @rpc_call
    async def cancel(self) -> None:
        """Withdraw the request (pending, or approved and not yet run)."""
        await self._cap.cancel()


@dataclass(frozen=True)
class AskResult:
    """The answer to a request: accepted with an id and a ticket, or refused with the reason."""

    accepted: bool
    reason: str
    approval_id: str
    ticket: ApprovalTicketClient | None


class ApprovalRequestsClient:
    """Asking for approval, as the jobs service does."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def ask(self, request: ApprovalRequest) -> AskResult:
        """Ask; the service checks the program, the runs and the requester's role."""
        call = self._cap.ask_request()
        request_to_wire(request, call.request)
        response = await call.send()
        ticket = ApprovalTicketClient(response.ticket) if response.accepted else None
        return AskResult(
            bool(response.accepted), str(response.reason), str(response.approvalId), ticket
        )

    @rpc_call
    async def ticket(self, approval_id: str) -> ApprovalTicketClient | None:
        """A fresh ticket for a request asked earlier; None when there is no such request."""
        response = await self._cap.ticket(approval_id)
        return ApprovalTicketClient(response.ticket) if response.found else None


class ApprovalDeskClient:
    """The approval desk, as the web console uses it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def pending(self) -> list[ApprovalRecord]:
        """Every request still waiting for a signature, oldest first."""
        return list((await self.pending_with_safety()).records)

    @rpc_call
    async def pending_with_safety(self) -> PendingApprovals:
        """The queue and the safety state the approval service sees now ("safety now")."""
        response = await self._cap.pending()
        return PendingApprovals(
            records=tuple(record_from_wire(r) for r in response.requests),
            safety_now=wire.safety_from_wire(response.safetyNow),
        )

    @rpc_call
    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request in any state; None when there is no such request."""
        response = await self._cap.get(approval_id)
        return record_from_wire(response.record) if response.found else None

    @rpc_call
    async def history(self, limit: int = 100) -> list[ApprovalRecord]:
        """The newest requests in any state, newest first."""
        response = await self._cap.history(max(0, min(limit, 0xFFFFFFFF)))
        return [record_from_wire(r) for r in response.records]

    @rpc_call
    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Sign a request; the service verifies the password and the role itself."""
        call = self._cap.sign_request()
        call.approvalId = approval_id
        signature_to_wire(signature, call.signature)
        response = await call.send()
        return decision_from_wire(response.decision)

    @rpc_call
    async def leases(self) -> list[LeaseInfo]:
        """The cycle leases in force."""
        response = await self._cap.leases()
        return [lease_info_from_wire(info) for info in response.leases]

    @rpc_call
    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on a person's signature: (done, reason)."""
        call = self._cap.revokeLease_request()
        call.leaseId = lease_id
        signature_to_wire(signature, call.signature)
        response = await call.send()
        return bool(response.done), str(response.reason)


class IdentityClient:
    """Logins and sessions, as the web console uses them."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def login(self, username: str, password: str, terminal: str) -> LoginResult:
        """Verify the credentials (the identity service does) and open a session."""
        response = await self._cap.login(username, password, terminal)
        return login_result_from_wire(response.result)

    @rpc_call
    async def check(self, token: str, touch: bool = True) -> Session | None:
        """The session behind a token; None when it is not a valid session.

        With `touch` (the default) the check refreshes the session's inactivity expiry; a
        background reader (the console's event stream) passes False.
        """
        response = await self._cap.check(token, touch)
        return session_from_wire(response.session) if response.valid else None

    @rpc_call
    async def logout(self, token: str) -> None:
        """End the session; idempotent."""
        await self._cap.logout(token)

    @rpc_call
    async def account_roles(self, username: str) -> frozenset[Role]:
        """The roles of an enabled account; empty for an unknown or disabled one."""
        response = await self._cap.accountRoles(username)
        return roles_from_wire(response.roles)


class UserAdminClient:
    """User management, as the web console relays it for an administrator's session."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def list_users(self, admin_token: str) -> UserListing:
        """Every user, by name; refused unless the token is an admin's session."""
        response = await self._cap.list(admin_token)
        return UserListing(
            result=admin_result_from_wire(response.result),
            users=tuple(user_from_wire(user) for user in response.users),
        )

    @rpc_call
    async def add_user(
        self, admin_token: str, username: str, roles: frozenset[Role], password: str
    ) -> AdminResult:
        """Create an enabled user with an initial password."""
        response = await self._cap.add(admin_token, username, roles_to_wire(roles), password)
        return admin_result_from_wire(response.result)

    @rpc_call
    async def reset_password(self, admin_token: str, username: str, password: str) -> AdminResult:
        """Give a user a new password; their sessions end."""
        response = await self._cap.resetPassword(admin_token, username, password)
        return admin_result_from_wire(response.result)

    @rpc_call
    async def disable(self, admin_token: str, username: str) -> AdminResult:
        """Disable a user; their sessions end. Not oneself, not the last admin."""
        return admin_result_from_wire((await self._cap.disable(admin_token, username)).result)

    @rpc_call
    async def enable(self, admin_token: str, username: str) -> AdminResult:
        """Let a disabled user log in again."""
        return admin_result_from_wire((await self._cap.enable(admin_token, username)).result)

    @rpc_call
    async def set_roles(
        self, admin_token: str, username: str, roles: frozenset[Role]
    ) -> AdminResult:
        """Replace a user's roles; an admin keeps their own admin role."""
        response = await self._cap.setRoles(admin_token, username, roles_to_wire(roles))
        return admin_result_from_wire(response.result)
