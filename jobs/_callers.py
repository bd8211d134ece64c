"""Who is behind a job call: the person of the identity session it carries, resolved here.

A job order names a person in its history, the ledger and the approval request it leads to, so
the jobs service does not take that name from the relaying service (DESIGN §2): every call to
its JobOrders carries the person's identity session (`Actor.session`: a console login, or the
session the identity service opened when the MES gateway verified an OPC UA user), and the jobs
service asks the identity service itself who that is and which roles they hold now. A call
without a session, with a session that does not resolve, naming another person than its
session's, or by someone whose roles may not steer jobs is refused and ledgered
(`actor.unresolved`). The session itself is never stored or logged.
"""

from __future__ import annotations

import logging
from typing import Protocol

from cell import Actor, AuditEntryDraft, CapabilityRevoked, Clock, Role, ServiceContext, Session
from cell._approvalcaps import IdentityClient
from cell._waits import within

log = logging.getLogger(__name__)

UNRESOLVED_ACTION = "actor.unresolved"
# Operators and above at the console, the MES role (and admins) over OPC UA (web/_roles.py and
# gateways/mes/_users.py decide per route and method; this is the outer bound).
JOB_ROLES = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN, Role.MES})
CHECK_TIMEOUT_S = 2.0
_NAME_MAX_CHARS = 64


class SessionCheck(Protocol):
    """Looks an identity session up: the session, or None when it is not valid."""

    async def __call__(self, token: str) -> Session | None:
        """The session behind `token`."""
        ...


class Recorder(Protocol):
    """Appends an entry to the service's ledger."""

    async def __call__(self, draft: AuditEntryDraft) -> int:
        """Append; the ledger's sequence number."""
        ...


class GrantedSessionCheck:
    """Identity.check through the jobs service's grant, re-granted once after a revocation."""

    def __init__(self, context: ServiceContext) -> None:
        self._context = context
        self._identity = IdentityClient(context.grants.raw("identity"))

    async def __call__(self, token: str) -> Session | None:
        """The session behind `token` (the check counts as use: it refreshes the session)."""
        try:
            return await self._identity.check(token)
        except CapabilityRevoked:
            self._identity = IdentityClient(await self._context.grants.regrant("identity"))
            return await self._identity.check(token)


class CallerResolver:
    """Turns a bound actor into the person its identity session names, or refuses it."""

    def __init__(self, check: SessionCheck, record: Recorder, clock: Clock) -> None:
        self._check = check
        self._record = record
        self._clock = clock
        self.refused = 0

    async def __call__(self, actor: Actor, method: str) -> Actor | str:
        """The actor with the session's person (and no session), or why the call is refused."""
        if not actor.session:
            return await self._refuse(
                actor,
                method,
                "no identity session came with the call: the jobs service takes the person from "
                "a session (a console login, an OPC UA user's), never from a name",
            )
        try:
            session = await within(self._clock, CHECK_TIMEOUT_S, self._check(actor.session))
        except Exception as err:
            log.warning("cannot check an identity session now: %s", err)
            return await self._refuse(
                actor,
                method,
                "the identity service cannot check the caller's session now; nothing was done, "
                "try again",
            )
        if session is None:
            return await self._refuse(
                actor,
                method,
                "the caller's identity session is not valid (expired, logged out or unknown); "
                "log in again",
            )
        claimed = actor.person.strip().lower()
        if claimed and claimed != session.username:
            return await self._refuse(
                actor,
                method,
                f"the call names {actor.person[:_NAME_MAX_CHARS]!r}, but its identity session is "
                f"{session.username!r}'s",
                session=session,
            )
        if not session.roles & JOB_ROLES:
            shown = ", ".join(sorted(role.value for role in session.roles)) or "no role"
            return await self._refuse(
                actor,
                method,
                f"{session.username} ({shown}) may not submit or steer job orders",
                session=session,
            )
        return Actor(service=actor.service, person=session.username, terminal=actor.terminal)

    async def _refuse(
        self, actor: Actor, method: str, reason: str, session: Session | None = None
    ) -> str:
        self.refused += 1
        draft = AuditEntryDraft(
            action=UNRESOLVED_ACTION,
            result="refused",
            person=session.username if session is not None else "",
            parameters={
                "method": method,
                "service": actor.service,
                "claimed_person": actor.person[:_NAME_MAX_CHARS],
                "terminal": actor.terminal[:128],
                "reason": reason,
            },
        )
        try:
            await self._record(draft)
        except Exception as err:  # the refusal stands; only its record is missing
            log.error("the ledger did not take %s: %s", UNRESOLVED_ACTION, err)
        return f"refused: {reason}"
