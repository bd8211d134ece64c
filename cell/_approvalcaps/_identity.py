"""The Identity capability: logins, session checks, logouts and account roles, as the web
console, the alarms service and the MES gateway use them.

The server adapts an `IdentityHandler` (the approval service's `IdentityService`); the client
returns frozen values. A refused login is a `LoginResult`, not an exception.
"""

from __future__ import annotations

from typing import Any, Protocol

from cell import _schema as schema
from cell._approvalcaps._identitywire import (
    login_result_from_wire,
    login_result_to_wire,
    roles_from_wire,
    roles_to_wire,
    session_from_wire,
    session_to_wire,
)
from cell._approvaltypes import LoginResult, Role, Session
from cell._errors import rpc_call


class IdentityHandler(Protocol):
    """What an Identity server delegates to."""

    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        """Verify credentials and open a session; failures are limited per `source`."""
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


class IdentityServer(schema.identity.Identity.Server):  # type: ignore[misc]
    """Serves an IdentityHandler as the Identity capability."""

    def __init__(self, handler: IdentityHandler) -> None:
        self._handler = handler

    async def login(
        self, username: str, password: str, terminal: str, source: str, _context: Any, **_: Any
    ) -> None:
        """Verify credentials and open a session."""
        result = await self._handler.login(str(username), str(password), str(terminal), str(source))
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


class IdentityClient:
    """Logins and sessions, as the web console uses them."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        """Verify the credentials (the identity service does) and open a session; `source` is
        where the attempt came from, which failed logins are counted and limited by."""
        response = await self._cap.login(username, password, terminal, source)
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
