"""Who an OPC UA session belongs to, and what their roles allow them to call.

`MesUser` is what this gateway decided at activation; `current_user()` the one whose Call is
being served; `may_call` and `may_acknowledge` the rules the method handlers and the permission
ruleset apply (deny by default); `certificate_users` the X.509 users of the config. The contract
of all of it is in gateways/mes/_security.py.
"""

from __future__ import annotations

import contextvars
import json
from dataclasses import dataclass, field
from typing import Literal, Protocol

from cell import LoginResult, Role, Session, Settings

Via = Literal["password", "certificate", "anonymous"]

LOGIN_TIMEOUT_S = 3.0  # below the asyncua client's 4 s request timeout
OPCUA_ROLES = frozenset({Role.MES, Role.VIEWER, Role.ADMIN})
JOB_ROLES = frozenset({Role.MES, Role.ADMIN})
# Operators and above acknowledge alarms (ISA-18.2); the alarm service checks again itself.
ALARM_ACK_ROLES = frozenset({Role.OPERATOR, Role.SUPERVISOR, Role.ADMIN})
JOB_METHODS = frozenset(
    {
        "Store",
        "StoreAndStart",
        "Start",
        "Stop",  # ISA-95 Stop and the vendor object's Stop
        "RequestFaultReset",  # the vendor object's: only asks, a person approves it
        "Abort",
        "Pause",
        "Resume",
        "Cancel",
        "Clear",
        "Update",
        "RevokeStart",
        "RequestJobResponseByJobOrderID",
        "RequestJobResponseByJobOrderState",
    }
)


class IdentityPort(Protocol):
    """The part of the Identity capability the MES server uses (`cell.IdentityClient`)."""

    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        """Verify the credentials and open a session; failures are limited per `source`."""
        ...

    async def logout(self, token: str) -> None:
        """End a session."""
        ...

    async def account_roles(self, username: str) -> frozenset[Role]:
        """The roles of an enabled account; empty for an unknown or disabled one."""
        ...

    async def check(self, token: str, touch: bool = True) -> Session | None:
        """The identity session behind a token (refreshed when `touch`); None when not valid."""
        ...

    async def open_certificate_session(
        self, name: str, role: Role, thumbprint: str, terminal: str
    ) -> LoginResult:
        """An identity session for an X.509 user this gateway verified (CertificateSessions)."""
        ...


@dataclass(frozen=True, slots=True)
class MesUser:
    """Who an OPC UA session belongs to, as this gateway decided at activation."""

    name: str
    roles: frozenset[Role]
    via: Via
    terminal: str = ""  # "opcua:<client address>", for the records of what this user asks
    # The identity session kept for job and alarm calls, from which the jobs and alarm services
    # resolve the person themselves (gateways/mes/_security.py); never logged.
    identity_token: str = field(default="", repr=False, compare=False)

    @property
    def may_change_jobs(self) -> bool:
        """Whether this user may call the job order methods."""
        return bool(self.roles & JOB_ROLES)


ANONYMOUS = MesUser("anonymous", frozenset({Role.VIEWER}), "anonymous")

_CALLER: contextvars.ContextVar[MesUser | None] = contextvars.ContextVar(
    "mes_opcua_caller", default=None
)


def current_user() -> MesUser | None:
    """The user whose Call is being served; None outside a client's call."""
    return _CALLER.get()


def may_call(user: MesUser | None, method: str) -> bool:
    """Whether `user` may call the method with this BrowseName; deny by default."""
    return user is not None and user.may_change_jobs and method in JOB_METHODS


def may_acknowledge(user: MesUser | None) -> bool:
    """Whether `user`'s roles may acknowledge alarms (operators and above)."""
    return user is not None and bool(user.roles & ALARM_ACK_ROLES)


@dataclass(frozen=True, slots=True)
class CertificateUser:
    """One line of `[mes.certificate_users]`: a user certificate's name and role."""

    name: str
    role: Role


def certificate_users(settings: Settings) -> dict[str, CertificateUser]:
    """The `[mes.certificate_users]` table, by thumbprint (the config checked its form)."""
    if not settings.mes_certificate_users_json:
        return {}
    table = json.loads(settings.mes_certificate_users_json)
    return {
        thumbprint: CertificateUser(str(entry["name"]), Role(entry["role"]))
        for thumbprint, entry in table.items()
    }
