"""Relays from a service's Port protocols to the current client of a granted capability.

The console and the MES gateway hold the same grants (jobOrders, alarmView and alarmActions,
identity; the MES gateway also stop) through a `FreshGrant`, so a call always reaches the client
in place after the last revocation; these classes fit both services' Ports structurally. A call
raises `CapabilityError` while the issuing service is down or restarting.
"""

from __future__ import annotations

from cell._alarmcaps import AlarmActionsClient, AlarmViewClient
from cell._alarmtypes import (
    ActionResult,
    AlarmAction,
    AlarmInfo,
    AlarmKpis,
    JournalEntry,
    JournalQuery,
)
from cell._approvalcaps import CertificateSessionsClient, IdentityClient
from cell._approvaltypes import LoginResult, Role, Session
from cell._caps import StopClient
from cell._freshgrant import FreshGrant
from cell._jobcaps import JobOrdersClient
from cell._jobtypes import JobOrder, JobStatus, Transition, TransitionResult
from cell._types import Actor, CommandResult


class JobOrdersRelay:
    """Submits and steers job orders through the current jobOrders grant."""

    def __init__(self, orders: FreshGrant[JobOrdersClient]) -> None:
        self._orders = orders

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Relay."""
        return await self._orders.client.submit(actor, order, start)

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Relay."""
        return await self._orders.client.update(actor, order)

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str = ""
    ) -> TransitionResult:
        """Relay."""
        return await self._orders.client.control(actor, job_order_id, transition, reason)

    async def list(self) -> list[JobStatus]:
        """Relay."""
        return await self._orders.client.list()

    async def get(self, job_order_id: str) -> JobStatus | None:
        """Relay."""
        return await self._orders.client.get(job_order_id)

    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """Relay."""
        return await self._orders.client.cell_stopped(actor, reason)

    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Relay."""
        return await self._orders.client.request_fault_reset(actor)


class AlarmsRelay:
    """Reads alarms and relays people's alarm actions through the current alarmView and
    alarmActions grants."""

    def __init__(
        self, view: FreshGrant[AlarmViewClient], actions: FreshGrant[AlarmActionsClient]
    ) -> None:
        self._view = view
        self._actions = actions

    async def active(self) -> list[AlarmInfo]:
        """Relay."""
        return await self._view.client.active()

    async def journal(self, query: JournalQuery) -> list[JournalEntry]:
        """Relay."""
        return await self._view.client.journal(query)

    async def kpis(self, from_ns: int, to_ns: int) -> AlarmKpis:
        """Relay."""
        return await self._view.client.kpis(from_ns, to_ns)

    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str,
        duration_s: int,
        session_token: str = "",
    ) -> ActionResult:
        """Relay, with the person's identity session: the alarm service verifies it itself."""
        return await self._actions.client.act(
            key, action, actor, roles, comment, duration_s, session_token
        )


class StopRelay:
    """Asks for a normal cycle stop through the current stop grant."""

    def __init__(self, grant: FreshGrant[StopClient]) -> None:
        self._grant = grant

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Relay."""
        return await self._grant.client.stop(actor, reason)


class IdentityRelay:
    """Logs people in and checks their sessions through the current identity grant (and opens
    certificate users' sessions through `certificates`, where the holder has that grant)."""

    def __init__(
        self,
        grant: FreshGrant[IdentityClient],
        certificates: FreshGrant[CertificateSessionsClient] | None = None,
    ) -> None:
        self._grant = grant
        self._certificates = certificates

    async def open_certificate_session(
        self, name: str, role: Role, thumbprint: str, terminal: str
    ) -> LoginResult:
        """Relay: the identity service bounds what a verified certificate may be."""
        if self._certificates is None:
            return LoginResult(ok=False, reason="this service holds no CertificateSessions")
        return await self._certificates.client.open(name, role, thumbprint, terminal)

    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        """Relay: the identity service checks the password, never the calling process."""
        return await self._grant.client.login(username, password, terminal, source)

    async def check(self, token: str, touch: bool = True) -> Session | None:
        """Relay a session check."""
        return await self._grant.client.check(token, touch)

    async def logout(self, token: str) -> None:
        """Relay a logout."""
        await self._grant.client.logout(token)

    async def account_roles(self, username: str) -> frozenset[Role]:
        """Relay an account check."""
        return await self._grant.client.account_roles(username)
