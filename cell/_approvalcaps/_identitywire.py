"""Conversions between the identity value types and the structs of `identity.capnp`.

The facades of Identity and UserAdmin use them on both sides. A role or a refusal this side does
not know is never widened: an unknown role is dropped, an unknown refusal still reads as refused.
"""

from __future__ import annotations

from typing import Any

from cell._approvaltypes import AdminRefusal, AdminResult, LoginResult, Role, Session, UserInfo


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part.capitalize() for part in rest)


_ROLE_TO_WIRE = {role: role.value for role in Role}
_ROLE_FROM_WIRE = {name: role for role, name in _ROLE_TO_WIRE.items()}
_REFUSAL_TO_WIRE = {refusal: _camel(refusal.value) for refusal in AdminRefusal}
_REFUSAL_FROM_WIRE = {name: refusal for refusal, name in _REFUSAL_TO_WIRE.items()}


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
    msg.retryAfterS = max(0, min(result.retry_after_s, 0xFFFFFFFF))
    if result.session is not None:
        session_to_wire(result.session, msg.session)


def login_result_from_wire(msg: Any) -> LoginResult:
    """Read a LoginResult struct."""
    session = session_from_wire(msg.session) if msg._has("session") else None
    ok = bool(msg.ok) and session is not None
    retry_after_s = 0 if ok else int(msg.retryAfterS)
    return LoginResult(ok=ok, reason=str(msg.reason), session=session, retry_after_s=retry_after_s)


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
