"""`cell user add|passwd|disable|enable|list`: the identity store from the command line.

Passwords never travel on the command line: they are typed twice at a prompt, or read as one
line from standard input with `--password-stdin`. Every change is written with an outbox row
that the running approval service copies into the audit ledger. Exit status: 0 done, 1 refused
(the user exists, is unknown, the passwords differ, ...), 2 usage error; never a traceback.
"""

from __future__ import annotations

import argparse
import getpass
import sqlite3
import sys
import time
from pathlib import Path
from typing import Final, TextIO

from argon2 import PasswordHasher

from cell._approvaltypes import UserInfo
from cell.approval._accounts import (
    IdentityError,
    InvalidUserError,
    check_new_password,
    default_hasher,
    parse_roles,
)
from cell.approval._db import StoreError
from cell.approval._identitystore import IdentityStore, identity_db_path

EXIT_OK: Final = 0
EXIT_REFUSED: Final = 1
EXIT_USAGE: Final = 2
DEFAULT_STATE_DIR: Final = ".cell-sim"
_ROLES: Final = ("viewer", "operator", "supervisor", "admin", "mes")


class _UsageError(Exception):
    """The command line cannot be carried out as given."""


def _add_state_dir(parser: argparse.ArgumentParser) -> None:
    # SUPPRESS keeps a --state-dir given before the subcommand from being overwritten.
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=argparse.SUPPRESS,
        help=f"state directory (default {DEFAULT_STATE_DIR}); the users are in "
        "<state-dir>/approval/identity.sqlite3",
    )


def add_user_commands(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse.ArgumentParser:
    """Add `user add|passwd|disable|enable|list` to a parser's subcommands; return its parser."""
    user = subparsers.add_parser(
        "user",
        help="add, change, disable, enable or list users of the console and approvals",
        description="Manage the users who log in to the console and sign approvals. "
        "Exit status: 0 done, 1 refused, 2 usage error.",
    )
    commands = user.add_subparsers(dest="user_command", metavar="{add,passwd,disable,enable,list}")
    commands.required = True
    add = commands.add_parser("add", help="create a user with one or more roles")
    add.add_argument("name", help="user name (lower-case letters, digits, . _ -)")
    add.add_argument(
        "--role",
        dest="roles",
        action="append",
        required=True,
        choices=_ROLES,
        help="a role; repeat for several",
    )
    add.add_argument(
        "--password-stdin", action="store_true", help="read the password from standard input"
    )
    passwd = commands.add_parser("passwd", help="set a new password (ends the user's sessions)")
    passwd.add_argument("name")
    passwd.add_argument(
        "--password-stdin", action="store_true", help="read the password from standard input"
    )
    for name, text in (
        ("disable", "disable a user (ends their sessions; they cannot log in or sign)"),
        ("enable", "enable a disabled user"),
    ):
        parser = commands.add_parser(name, help=text)
        parser.add_argument("name")
        _add_state_dir(parser)
    listing = commands.add_parser("list", help="list users and their roles")
    for parser in (add, passwd, listing):
        _add_state_dir(parser)
    _add_state_dir(user)
    return user


def _read_password(args: argparse.Namespace, stdin: TextIO) -> str:
    if getattr(args, "password_stdin", False):
        line = stdin.readline()
        password = line[:-1] if line.endswith("\n") else line
        if not password:
            raise _UsageError("no password on standard input")
        return password
    if not stdin.isatty():
        raise _UsageError("no terminal to ask for the password on; use --password-stdin")
    first = getpass.getpass("new password: ")
    check_new_password(first)
    second = getpass.getpass("new password again: ")
    if first != second:
        raise InvalidUserError("the two passwords differ; nothing was changed")
    return first


def _when(wall_ns: int) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(wall_ns / 1e9))


def _user_line(user: UserInfo) -> str:
    roles = ",".join(sorted(role.value for role in user.roles))
    state = "disabled" if user.disabled else "enabled"
    return f"{user.username:<20} {roles:<28} {state:<9} changed {_when(user.updated_at_ns)}"


def _run(args: argparse.Namespace, store: IdentityStore, stdin: TextIO) -> int:
    command = args.user_command
    if command == "list":
        users = store.users()
        if not users:
            print("no users yet: create an admin with `cell user add --role admin NAME`")
        for user in users:
            print(_user_line(user))
        return EXIT_OK
    if command == "add":
        roles = parse_roles(args.roles)
        password = _read_password(args, stdin)
        user = store.add_user(args.name, password, roles)
        print(f"user {user.username} added with role(s) {', '.join(sorted(args.roles))}")
        return EXIT_OK
    if command == "passwd":
        if store.user(args.name) is None:
            print(f"cell user: no user {args.name!r}", file=sys.stderr)
            return EXIT_REFUSED
        store.set_password(args.name, _read_password(args, stdin))
        print(f"password of {args.name} changed; their sessions ended")
        return EXIT_OK
    if command in ("disable", "enable"):
        disabled = command == "disable"
        changed = store.set_disabled(args.name, disabled)
        if not changed:
            print(f"user {args.name} was already {command}d")
        elif disabled:
            print(f"user {args.name} disabled; their sessions ended")
        else:
            print(f"user {args.name} enabled")
        return EXIT_OK
    raise _UsageError(f"unknown user command {command!r}")


def run_user_command(
    args: argparse.Namespace,
    stdin: TextIO | None = None,
    hasher: PasswordHasher | None = None,
) -> int:
    """Run a parsed `user` command; one line of output; 0 done, 1 refused, 2 usage error."""
    state_dir = Path(getattr(args, "state_dir", None) or DEFAULT_STATE_DIR)
    try:
        store = IdentityStore(identity_db_path(state_dir), hasher or default_hasher(), time.time_ns)
    except (StoreError, OSError, sqlite3.Error) as err:
        print(f"cell user: error: {err}", file=sys.stderr)
        return EXIT_REFUSED
    try:
        return _run(args, store, stdin or sys.stdin)
    except _UsageError as err:
        print(f"cell user: {err}", file=sys.stderr)
        return EXIT_USAGE
    except IdentityError as err:
        print(f"cell user: {err}", file=sys.stderr)
        return EXIT_REFUSED
    except (StoreError, OSError, sqlite3.Error) as err:
        print(f"cell user: error: {err}", file=sys.stderr)
        return EXIT_REFUSED
    except (KeyboardInterrupt, EOFError):
        print("cell user: interrupted; nothing was changed", file=sys.stderr)
        return EXIT_REFUSED
    finally:
        store.close()
