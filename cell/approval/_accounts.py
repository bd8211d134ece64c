"""The rules of an account: user names, roles, passwords and the hashes they are stored as.

A user name has one spelling (trimmed and lower-case) and one shape; a new password has a length
within limits (the simulator's published ones are exempt). Passwords are hashed with argon2id
(argon2-cffi's RFC 9106 low-memory profile: 64 MiB, t=3, p=4); the simulator, whose passwords are
all published, hashes at a low cost instead (8 MiB, one pass). A change that breaks a rule raises
an `IdentityError` whose message says which, in one line.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from argon2 import PasswordHasher

from cell._approvaltypes import Role

USER_NAME_RULE = "1 to 64 characters: lower-case letters, digits, '.', '_' or '-', not first"
MIN_PASSWORD_LENGTH = 8
MAX_PASSWORD_LENGTH = 1024
MAX_USER_NAME_LENGTH = 64
_USER_NAME = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")


def default_hasher() -> PasswordHasher:
    """The production hasher: argon2id, 64 MiB, 3 passes, 4 lanes (RFC 9106 low-memory)."""
    return PasswordHasher()


def sim_hasher() -> PasswordHasher:
    """The simulator's hasher: argon2id, 8 MiB, 1 pass, 1 lane.

    Every simulated user's password is published (`op1-sim`, ...), so a costly hash would guard
    nothing and cost about a second at every start of a simulated cell and a tenth of one at
    every login and signature.
    """
    return PasswordHasher(time_cost=1, memory_cost=8 * 1024, parallelism=1)


def normalize_user_name(name: str) -> str:
    """The one spelling of a user name: trimmed and lower-case, so `Op1` cannot pass for `op1`."""
    return name.strip().lower()


def parse_roles(names: Iterable[str]) -> frozenset[Role]:
    """Roles by name; raises InvalidUserError naming the unknown one."""
    roles = set()
    for name in names:
        try:
            roles.add(Role(name.strip().lower()))
        except ValueError:
            known = ", ".join(role.value for role in Role)
            raise InvalidUserError(f"unknown role {name!r} (known: {known})") from None
    return frozenset(roles)


class IdentityError(Exception):
    """A user-management request cannot be carried out; the message says why, in one line."""


class InvalidUserError(IdentityError):
    """A user name, role or password breaks the rules."""


class UserExistsError(IdentityError):
    """There is already a user with that name."""


class UnknownUserError(IdentityError):
    """There is no user with that name."""


def valid_user_name(name: str) -> str:
    """The normalized name of a new user; raises InvalidUserError when it breaks the rule."""
    username = normalize_user_name(name)
    if not _USER_NAME.fullmatch(username):
        raise InvalidUserError(f"user name {name!r} is not allowed: {USER_NAME_RULE}")
    return username


def check_new_password(password: str) -> None:
    """Refuse a password too short or too long to be set (sim passwords are exempt)."""
    if len(password) < MIN_PASSWORD_LENGTH:
        raise InvalidUserError(f"the password must have at least {MIN_PASSWORD_LENGTH} characters")
    if len(password) > MAX_PASSWORD_LENGTH:
        raise InvalidUserError(f"the password must have at most {MAX_PASSWORD_LENGTH} characters")
