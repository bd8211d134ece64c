"""User management for administrators: the `UserAdmin` capability's logic, over the identity store.

Every call carries the administrator's own session token and is checked here, not by the caller:
the session must be valid and have the admin role. Two guard rails keep the cell manageable: an
admin cannot disable themselves or take away their own admin role, and the last enabled admin
cannot be disabled or demoted. The checks and the change they guard run without an `await`
between them, so two calls in this process cannot both pass a check that only one may pass.

A change goes to the store's outbox in the same transaction as the change itself, naming the
admin as the person, and the outbox is drained into the ledger at once (housekeeping retries when
the ledger is down), so a change is never lost to the ledger. A refusal changes nothing and is
recorded directly. Passwords never reach the ledger or a log.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from cell._approvaltypes import AdminRefusal, AdminResult, Role, UserInfo, UserListing
from cell._types import AuditEntryDraft
from cell.approval._accounts import (
    InvalidUserError,
    UserExistsError,
    check_new_password,
    normalize_user_name,
    valid_user_name,
)
from cell.approval._identity import IdentityService, Recorder
from cell.approval._identitystore import IdentityStore

log = logging.getLogger(__name__)

REFUSED_ACTION = "identity.admin_refused"
_LEDGER_NAME_MAX = 128


class _Refused(Exception):
    """Raised inside one call to end it with a refusal; never leaves this module."""

    def __init__(
        self, refusal: AdminRefusal, reason: str, field: str = "", person: str = ""
    ) -> None:
        super().__init__(reason)
        self.result = AdminResult(done=False, reason=reason, refusal=refusal, field=field)
        # Who was refused, when it is known before the admin is (a session without the role).
        self.person = person


def _last_admin(username: str) -> str:
    return (
        f"{username!r} is the last enabled admin; without one nobody could manage users "
        "(make another user an admin first)"
    )


def _role_names(roles: frozenset[Role]) -> str:
    return ", ".join(sorted(role.value for role in roles)) or "none"


class UserAdminService:
    """List, add, disable and enable users, reset passwords and set roles, for admins only."""

    def __init__(self, identity: IdentityService, store: IdentityStore, record: Recorder) -> None:
        self._identity = identity
        self._store = store
        self._record = record

    async def list_users(self, admin_token: str) -> UserListing:
        """Every user, by name, when the token is an admin's session."""
        try:
            await self._admin(admin_token)
        except _Refused as refused:
            await self._record_refusal(refused.person, "list", "", refused.result)
            return UserListing(result=refused.result)
        return UserListing(result=AdminResult(done=True), users=tuple(self._store.users()))

    async def add_user(
        self, admin_token: str, username: str, roles: frozenset[Role], password: str
    ) -> AdminResult:
        """Create an enabled user with an initial password."""

        def add(admin: str) -> AdminResult:
            try:
                name = valid_user_name(username)
            except InvalidUserError as err:
                raise _Refused(AdminRefusal.INVALID, str(err), "username") from None
            if not roles:
                raise _Refused(AdminRefusal.INVALID, "a user needs at least one role", "roles")
            self._password_rules(password)
            try:
                user = self._store.add_user(name, password, roles, person=admin)
            except UserExistsError as err:
                raise _Refused(AdminRefusal.USER_EXISTS, str(err), "username") from None
            return AdminResult(
                done=True, reason=f"user {name!r} added ({_role_names(roles)})", user=user
            )

        return await self._change(admin_token, "add", username, add)

    async def reset_password(self, admin_token: str, username: str, password: str) -> AdminResult:
        """Give a user a new password; their sessions end."""

        def reset(admin: str) -> AdminResult:
            user = self._existing(username)
            self._password_rules(password)
            ended = self._store.set_password(user.username, password, person=admin)
            return AdminResult(
                done=True,
                reason=f"password of {user.username!r} changed; {ended} session(s) ended",
                user=self._store.user(user.username),
                sessions_ended=ended,
            )

        return await self._change(admin_token, "reset_password", username, reset)

    async def disable(self, admin_token: str, username: str) -> AdminResult:
        """Stop a user from logging in and end their sessions; not oneself, not the last admin."""

        def disable(admin: str) -> AdminResult:
            user = self._existing(username)
            if user.disabled:
                return AdminResult(
                    done=True, reason=f"user {user.username!r} was already disabled", user=user
                )
            # The last admin first: it says more than "yourself" when both hold.
            if Role.ADMIN in user.roles and self._enabled_admins() <= 1:
                raise _Refused(AdminRefusal.LAST_ADMIN, _last_admin(user.username))
            if user.username == admin:
                raise _Refused(
                    AdminRefusal.SELF_LOCKOUT, "you cannot disable yourself; another admin can"
                )
            ended = self._store.session_count(user.username)
            self._store.set_disabled(user.username, True, person=admin)
            return AdminResult(
                done=True,
                reason=f"user {user.username!r} disabled; {ended} session(s) ended",
                user=self._store.user(user.username),
                sessions_ended=ended,
            )

        return await self._change(admin_token, "disable", username, disable)

    async def enable(self, admin_token: str, username: str) -> AdminResult:
        """Let a disabled user log in again."""

        def enable(admin: str) -> AdminResult:
            user = self._existing(username)
            if not self._store.set_disabled(user.username, False, person=admin):
                return AdminResult(
                    done=True, reason=f"user {user.username!r} was already enabled", user=user
                )
            return AdminResult(
                done=True,
                reason=f"user {user.username!r} enabled",
                user=self._store.user(user.username),
            )

        return await self._change(admin_token, "enable", username, enable)

    async def set_roles(
        self, admin_token: str, username: str, roles: frozenset[Role]
    ) -> AdminResult:
        """Replace a user's roles; an admin keeps their own admin role, the last admin theirs."""

        def set_roles(admin: str) -> AdminResult:
            user = self._existing(username)
            if not roles:
                raise _Refused(AdminRefusal.INVALID, "a user needs at least one role", "roles")
            demoted = Role.ADMIN in user.roles and Role.ADMIN not in roles
            if demoted and not user.disabled and self._enabled_admins() <= 1:
                raise _Refused(AdminRefusal.LAST_ADMIN, _last_admin(user.username), "roles")
            if demoted and user.username == admin:
                raise _Refused(
                    AdminRefusal.SELF_LOCKOUT,
                    "you cannot take away your own admin role; another admin can",
                    "roles",
                )
            changed = self._store.set_roles(user.username, roles, person=admin)
            now = "now" if changed else "already"
            return AdminResult(
                done=True,
                reason=f"user {user.username!r} {now} has the role(s) {_role_names(roles)}",
                user=self._store.user(user.username),
            )

        return await self._change(admin_token, "set_roles", username, set_roles)

    # -- the checks around every change ---------------------------------------------------

    async def _admin(self, admin_token: str) -> str:
        # Not a touch: the console's own check of the same request already counted as use.
        session = await self._identity.check(admin_token, touch=False)
        if session is None:
            raise _Refused(AdminRefusal.NOT_LOGGED_IN, "your session has ended; log in again")
        if Role.ADMIN not in session.roles:
            raise _Refused(
                AdminRefusal.NOT_ADMIN,
                f"only an admin may manage users; your roles are {_role_names(session.roles)}",
                person=session.username,
            )
        return session.username

    async def _change(
        self,
        admin_token: str,
        operation: str,
        username: str,
        change: Callable[[str], AdminResult],
    ) -> AdminResult:
        admin = ""
        try:
            admin = await self._admin(admin_token)
            # Synchronous from here to the commit: the guard rails see what the change changes.
            result = change(admin)
        except _Refused as refused:
            await self._record_refusal(refused.person or admin, operation, username, refused.result)
            return refused.result
        await self._ledger_now(operation)
        return result

    def _existing(self, username: str) -> UserInfo:
        user = self._store.user(username)
        if user is None:
            name = normalize_user_name(username)
            raise _Refused(AdminRefusal.UNKNOWN_USER, f"there is no user {name!r}")
        return user

    def _password_rules(self, password: str) -> None:
        try:
            check_new_password(password)
        except InvalidUserError as err:
            raise _Refused(AdminRefusal.INVALID, str(err), "password") from None

    def _enabled_admins(self) -> int:
        return sum(1 for u in self._store.users() if not u.disabled and Role.ADMIN in u.roles)

    # -- the ledger -----------------------------------------------------------------------

    async def _ledger_now(self, operation: str) -> None:
        try:
            await self._identity.ledger_user_changes()
        except Exception as err:
            # The change is in the outbox; housekeeping copies it once the ledger takes it.
            log.warning(
                "user change %s recorded later: the ledger did not take it (%s)", operation, err
            )

    async def _record_refusal(
        self, person: str, operation: str, username: str, result: AdminResult
    ) -> None:
        # `person` is "" when the token was no session: nobody verified made the attempt.
        refusal = result.refusal.value if result.refusal is not None else "refused"
        draft = AuditEntryDraft(
            action=REFUSED_ACTION,
            result=refusal,
            person=person,
            parameters={
                "operation": operation,
                "username": normalize_user_name(username)[:_LEDGER_NAME_MAX],
                "reason": result.reason,
                "field": result.field,
            },
        )
        try:
            await self._record(draft)
        except Exception as err:
            log.error("the ledger did not take a refused %s by %r: %s", operation, person, err)
