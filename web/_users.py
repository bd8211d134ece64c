"""`/api/users`: user management for administrators; the identity service decides, the web relays.

The role table lets only admins through, and every call passes the caller's own session token to
the identity service, which checks the session and the admin role again and applies the guard
rails (nobody locks themselves out, the last admin stays an admin). Its refusals come back typed
and become 401, 403, 404, 409 or 422 here. Passwords go to the identity service and nowhere else.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Path, status
from pydantic import BaseModel, ConfigDict, Field, Strict, StringConstraints

from cell._approvaltypes import AdminRefusal, AdminResult, Role, UserInfo
from cell._errors import ServiceUnavailable
from web._auth import CallerDep
from web._console import Console, ConsoleDep
from web._errors import (
    COMMON_RESPONSES,
    ApiError,
    ErrorValue,
    FieldErrorOut,
    Responses,
    answer,
)
from web._models import wall_time
from web._ports import UserAdminPort

router = APIRouter(prefix="/api/users", tags=["users"], responses=COMMON_RESPONSES)

# The identity service has the rules (`cell.approval`); these bounds only keep bodies small.
USERNAME_MAX_CHARS = 64
PASSWORD_MAX_CHARS = 1024

UserName = Annotated[
    str,
    StringConstraints(strip_whitespace=True, min_length=1, max_length=USERNAME_MAX_CHARS),
    Field(description="Lower-case letters, digits, '.', '_' or '-', not first; 1 to 64."),
]
Password = Annotated[
    str,
    Field(
        min_length=1,
        max_length=PASSWORD_MAX_CHARS,
        description="At least 8 characters; sent to the identity service only, never stored "
        "or recorded by the console.",
    ),
]
# A role arrives as its name: JSON has no enum instances, so the role itself is not strict.
Roles = Annotated[
    list[Annotated[Role, Strict(False)]],
    Field(min_length=1, max_length=len(Role), description="At least one role."),
]
UserPath = Annotated[str, Path(min_length=1, max_length=USERNAME_MAX_CHARS)]


class _Request(BaseModel):
    # Strict and closed: a misspelt field is an error, never a default.
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class UserIn(_Request):
    """A new user: name, roles and an initial password."""

    username: UserName
    roles: Roles
    password: Password


class PasswordIn(_Request):
    """A new password for a user; their sessions end."""

    password: Password


class RolesIn(_Request):
    """The user's roles from now on (they replace the old ones)."""

    roles: Roles


class UserOut(_Response):
    """A user as an administrator sees it; never the password."""

    username: str
    roles: list[Role]
    disabled: bool = Field(description="A disabled user cannot log in and has no sessions.")
    created_at: datetime | None
    updated_at: datetime | None = Field(
        description="The last change to the account (password, roles, enabled or disabled)."
    )


class UserChangeOut(_Response):
    """A change that was made: the user as it stands now, and what happened, in words."""

    user: UserOut | None
    message: str
    sessions_ended: int = Field(description="The user's sessions the change ended.")


class AdminRefusalOut(FieldErrorOut):
    """A user-management call the identity service refused."""

    refusal: str = Field(description="not_admin, unknown_user, self_lockout, last_admin, ...")


_REFUSALS: Responses = {
    403: answer("Not an admin (checked here and by the identity service)."),
    404: answer("No user with that name.", AdminRefusalOut),
    409: answer(
        "The user exists already, or the change would lock you or the last admin out.",
        AdminRefusalOut,
    ),
    422: answer("A field is wrong; `field` names it.", FieldErrorOut),
}
_REFUSAL_STATUS = {
    AdminRefusal.NOT_LOGGED_IN: 401,
    AdminRefusal.NOT_ADMIN: 403,
    AdminRefusal.UNKNOWN_USER: 404,
    AdminRefusal.USER_EXISTS: 409,
    AdminRefusal.SELF_LOCKOUT: 409,
    AdminRefusal.LAST_ADMIN: 409,
    AdminRefusal.INVALID: 422,
}


def user_out(user: UserInfo) -> UserOut:
    """The API view of a user."""
    return UserOut(
        username=user.username,
        roles=sorted(user.roles, key=lambda role: role.value),
        disabled=user.disabled,
        created_at=wall_time(user.created_at_ns),
        updated_at=wall_time(user.updated_at_ns),
    )


def _port(console: Console) -> UserAdminPort:
    if console.users is None:
        raise ServiceUnavailable("this console was started without user management")
    return console.users


def _answer(result: AdminResult) -> UserChangeOut:
    if not result.done:
        refusal = result.refusal or AdminRefusal.NOT_ADMIN
        extra: dict[str, ErrorValue] = {"field": result.field or None, "refusal": refusal.value}
        raise ApiError(_REFUSAL_STATUS.get(refusal, 409), result.reason or "refused", extra=extra)
    return UserChangeOut(
        user=user_out(result.user) if result.user is not None else None,
        message=result.reason,
        sessions_ended=result.sessions_ended,
    )


@router.get("", response_model=list[UserOut], responses=_REFUSALS)
async def list_users(caller: CallerDep, console: ConsoleDep) -> list[UserOut]:
    """Every user, by name, with roles and whether disabled."""
    listing = await _port(console).list_users(caller.session.token)
    _answer(listing.result)
    return [user_out(user) for user in listing.users]


@router.post(
    "",
    response_model=UserChangeOut,
    status_code=status.HTTP_201_CREATED,
    responses=_REFUSALS,
)
async def add_user(body: UserIn, caller: CallerDep, console: ConsoleDep) -> UserChangeOut:
    """Add an enabled user with an initial password (at least 8 characters)."""
    result = await _port(console).add_user(
        caller.session.token, body.username, frozenset(body.roles), body.password
    )
    return _answer(result)


@router.post("/{username}/password", response_model=UserChangeOut, responses=_REFUSALS)
async def reset_password(
    username: UserPath, body: PasswordIn, caller: CallerDep, console: ConsoleDep
) -> UserChangeOut:
    """Give the user a new password; every session of theirs ends."""
    result = await _port(console).reset_password(caller.session.token, username, body.password)
    return _answer(result)


@router.post("/{username}/disable", response_model=UserChangeOut, responses=_REFUSALS)
async def disable_user(username: UserPath, caller: CallerDep, console: ConsoleDep) -> UserChangeOut:
    """Stop the user from logging in and end their sessions; not yourself, not the last admin."""
    return _answer(await _port(console).disable(caller.session.token, username))


@router.post("/{username}/enable", response_model=UserChangeOut, responses=_REFUSALS)
async def enable_user(username: UserPath, caller: CallerDep, console: ConsoleDep) -> UserChangeOut:
    """Let a disabled user log in again."""
    return _answer(await _port(console).enable(caller.session.token, username))


@router.put("/{username}/roles", response_model=UserChangeOut, responses=_REFUSALS)
async def set_roles(
    username: UserPath, body: RolesIn, caller: CallerDep, console: ConsoleDep
) -> UserChangeOut:
    """Replace the user's roles; their open sessions get the new roles at once."""
    result = await _port(console).set_roles(caller.session.token, username, frozenset(body.roles))
    return _answer(result)
