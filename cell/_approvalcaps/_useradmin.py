"""The UserAdmin capability: managing users, as the web console relays it for an administrator's
session.

Every call carries the admin's session token, and the service verifies it each time; the server
adapts a `UserAdminHandler`, the client returns `AdminResult`s (a refusal is one, with its reason).
"""

from __future__ import annotations

from typing import Any, Protocol

from cell import _schema as schema
from cell._approvalcaps._identitywire import (
    admin_result_from_wire,
    admin_result_to_wire,
    roles_from_wire,
    roles_to_wire,
    user_from_wire,
    user_to_wire,
)
from cell._approvaltypes import AdminResult, Role, UserListing
from cell._errors import rpc_call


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
