"""User management for admins: the session and role checked by the identity service itself, the
guard rails (nobody locks themselves out, the last admin stays), sessions ended, and the ledger.

The first tests run the service in the test's loop with a FakeClock and a fake ledger; the last
ones hold `userAdmin` and `identity` through the launcher's wrappers as the web row does, over
the real capability, and read the real ledger.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest

from cell import (
    AdminRefusal,
    FakeClock,
    IdentityClient,
    Role,
    UserAdminClient,
    schema,
)
from cell._launcher import Launcher
from cell.approval import IdentityService, IdentityStore, UserAdminService
from cell.audit import LedgerRecord, ledger_paths, search
from tests.cell.approval.conftest import FakeLedger

ADMIN = frozenset({Role.ADMIN})
OPERATOR = frozenset({Role.OPERATOR})


async def _token(identity: IdentityService, user: str, password: str = "") -> str:
    result = await identity.login(user, password or f"{user}-sim", "test")
    assert result.ok and result.session is not None, result.reason
    return result.session.token


@pytest.fixture
def admin_service(
    identity: IdentityService, identity_store: IdentityStore, ledger: FakeLedger
) -> UserAdminService:
    return UserAdminService(identity, identity_store, ledger)


async def test_a_non_admin_a_forged_and_an_expired_token_are_refused_and_recorded(
    admin_service: UserAdminService,
    identity: IdentityService,
    clock: FakeClock,
    ledger: FakeLedger,
) -> None:
    operator = await _token(identity, "op1")
    refused = await admin_service.disable(operator, "op2")
    assert not refused.done and refused.refusal is AdminRefusal.NOT_ADMIN
    assert "only an admin" in refused.reason
    listing = await admin_service.list_users(operator)
    assert listing.result.refusal is AdminRefusal.NOT_ADMIN and listing.users == ()

    forged = await admin_service.add_user("forged-token", "eve", ADMIN, "a-long-password")
    assert forged.refusal is AdminRefusal.NOT_LOGGED_IN

    admin = await _token(identity, "admin")
    await clock.advance(15 * 60)  # idle past the inactivity limit
    expired = await admin_service.set_roles(admin, "op1", ADMIN)
    assert expired.refusal is AdminRefusal.NOT_LOGGED_IN

    refusals = [e for e in ledger.entries if e.action == "identity.admin_refused"]
    assert [(e.person, e.result, e.parameters["operation"]) for e in refusals] == [
        ("op1", "not_admin", "disable"),
        ("op1", "not_admin", "list"),
        ("", "not_logged_in", "add"),
        ("", "not_logged_in", "set_roles"),
    ]
    assert ledger.actions("identity.user_") == []  # nothing changed
    assert all("a-long-password" not in str(e) for e in ledger.entries)


async def test_an_admin_cannot_lock_themselves_or_the_last_admin_out(
    admin_service: UserAdminService, identity: IdentityService, ledger: FakeLedger
) -> None:
    admin = await _token(identity, "admin")
    # The sim cell has one admin: demoting or disabling them would leave nobody to manage users.
    last = await admin_service.set_roles(admin, "admin", OPERATOR)
    assert last.refusal is AdminRefusal.LAST_ADMIN and last.field == "roles"
    assert (await admin_service.disable(admin, "admin")).refusal is AdminRefusal.LAST_ADMIN
    # With a second admin, it is still not yours to do.
    assert (await admin_service.add_user(admin, "admin2", ADMIN, "second-admin-pw")).done
    own_role = await admin_service.set_roles(admin, "admin", OPERATOR)
    assert own_role.refusal is AdminRefusal.SELF_LOCKOUT
    assert (await admin_service.disable(admin, "admin")).refusal is AdminRefusal.SELF_LOCKOUT
    # Another admin may.
    admin2 = await _token(identity, "admin2", "second-admin-pw")
    assert (await admin_service.set_roles(admin2, "admin", frozenset({Role.SUPERVISOR}))).done
    assert identity.roles_of("admin") == frozenset({Role.SUPERVISOR})
    results = [e.result for e in ledger.entries if e.action == "identity.admin_refused"]
    assert results == ["last_admin", "last_admin", "self_lockout", "self_lockout"]


async def test_password_roles_and_names_are_checked_and_name_the_field(
    admin_service: UserAdminService, identity: IdentityService
) -> None:
    admin = await _token(identity, "admin")
    short = await admin_service.add_user(admin, "newbie", OPERATOR, "short")
    assert (short.refusal, short.field) == (AdminRefusal.INVALID, "password")
    assert "at least 8" in short.reason
    bad_name = await admin_service.add_user(admin, "-x y", OPERATOR, "long-enough-pw")
    assert (bad_name.refusal, bad_name.field) == (AdminRefusal.INVALID, "username")
    no_roles = await admin_service.add_user(admin, "newbie", frozenset(), "long-enough-pw")
    assert (no_roles.refusal, no_roles.field) == (AdminRefusal.INVALID, "roles")
    exists = await admin_service.add_user(admin, "OP1", OPERATOR, "long-enough-pw")
    assert exists.refusal is AdminRefusal.USER_EXISTS
    unknown = await admin_service.reset_password(admin, "ghost", "long-enough-pw")
    assert unknown.refusal is AdminRefusal.UNKNOWN_USER
    weak = await admin_service.reset_password(admin, "op1", "short")
    assert (weak.refusal, weak.field) == (AdminRefusal.INVALID, "password")


async def test_disabling_and_a_new_password_end_the_users_sessions(
    admin_service: UserAdminService, identity: IdentityService, ledger: FakeLedger
) -> None:
    admin = await _token(identity, "admin")
    op1 = await _token(identity, "op1")
    done = await admin_service.disable(admin, "op1")
    assert done.done and done.sessions_ended == 1
    assert done.user is not None and done.user.disabled
    assert await identity.check(op1) is None
    assert (await admin_service.disable(admin, "op1")).reason.endswith("already disabled")
    assert (await admin_service.enable(admin, "op1")).done
    op1 = await _token(identity, "op1")
    reset = await admin_service.reset_password(admin, "op1", "op1-new-password")
    assert reset.done and reset.sessions_ended == 1
    assert await identity.check(op1) is None
    assert (await identity.login("op1", "op1-new-password", "t")).ok
    assert await identity.check(admin) is not None  # the admin's own session goes on
    changes = [
        (e.action, e.person, e.parameters["username"])
        for e in ledger.entries
        if e.action.startswith("identity.user_") and e.person  # not the sim cell's set-up
    ]
    assert changes == [
        ("identity.user_disable", "admin", "op1"),
        ("identity.user_enable", "admin", "op1"),
        ("identity.user_passwd", "admin", "op1"),
    ]
    assert all("op1-new-password" not in str(e) for e in ledger.entries)


async def test_a_change_the_ledger_cannot_take_now_is_recorded_once_it_can(
    admin_service: UserAdminService, identity: IdentityService, ledger: FakeLedger
) -> None:
    admin = await _token(identity, "admin")
    await identity.ledger_user_changes()  # the sim users
    ledger.down = True
    assert (await admin_service.add_user(admin, "late", OPERATOR, "late-password")).done
    ledger.down = False
    assert await identity.ledger_user_changes() == 1  # what housekeeping does every 2 s
    entry = ledger.last("identity.user_add")
    assert (entry.person, entry.parameters["username"], entry.parameters["by"]) == (
        "admin",
        "late",
        "test",
    )
    assert await identity.ledger_user_changes() == 0


# --- over the real capability, as the web row holds it ------------------------------------


async def _as_web(launcher: Launcher, capability: str) -> Any:
    wrapper = await launcher._wrap_grant("web", capability)
    return schema.CAPABILITY_INTERFACES[capability]._new_client(wrapper)


async def _ledger_entries(launcher: Launcher, prefix: str, count: int) -> list[LedgerRecord]:
    # The ledger service appends what it was sent in order; wait for the last of them.
    db = ledger_paths(launcher._settings.state_dir).db
    deadline = time.monotonic() + 10
    while True:
        entries = await asyncio.to_thread(search, db, action_prefix=prefix, limit=1000)
        if len(entries) >= count or time.monotonic() > deadline:
            return entries
        await asyncio.sleep(0.05)


@pytest.mark.timeout(90)
async def test_user_admin_over_the_capability_checks_the_session_and_records_the_admin(
    launcher: Launcher,
) -> None:
    identity = IdentityClient(await _as_web(launcher, "identity"))
    users = UserAdminClient(await _as_web(launcher, "userAdmin"))

    async def token(user: str, password: str = "") -> str:
        result = await identity.login(user, password or f"{user}-sim", "test")
        assert result.ok and result.session is not None, result.reason
        return result.session.token

    viewer = await token("viewer")
    admin = await token("admin")
    # Refused: a session without the role, a token nobody issued, oneself, the last admin.
    assert (await users.list_users(viewer)).result.refusal is AdminRefusal.NOT_ADMIN
    forged = await users.add_user("not-a-session", "eve", ADMIN, "eve-password")
    assert forged.refusal is AdminRefusal.NOT_LOGGED_IN
    assert (await users.set_roles(admin, "admin", OPERATOR)).refusal is AdminRefusal.LAST_ADMIN

    added = await users.add_user(admin, "carol", OPERATOR, "carol-password")
    assert added.done and added.user is not None and added.user.roles == OPERATOR
    carol = await token("carol", "carol-password")
    assert (await users.set_roles(admin, "carol", frozenset({Role.SUPERVISOR}))).done
    checked = await identity.check(carol)
    assert checked is not None and checked.roles == {Role.SUPERVISOR}  # at once
    reset = await users.reset_password(admin, "carol", "carol-password-2")
    assert reset.done and reset.sessions_ended == 1
    assert await identity.check(carol) is None
    carol = await token("carol", "carol-password-2")
    assert (await users.disable(admin, "admin")).refusal is AdminRefusal.LAST_ADMIN
    disabled = await users.disable(admin, "carol")
    assert disabled.done and disabled.sessions_ended == 1
    assert await identity.check(carol) is None
    assert not (await identity.login("carol", "carol-password-2", "test")).ok
    listing = await users.list_users(admin)
    assert listing.result.done
    state = {user.username: (user.roles, user.disabled) for user in listing.users}
    assert state["carol"] == (frozenset({Role.SUPERVISOR}), True)
    assert state["admin"] == (ADMIN, False)

    changes = await _ledger_entries(launcher, "identity.user_", 6 + 4)  # the sim users, then ours
    mine = [(e.action, e.person) for e in changes if e.parameters.get("username") == "carol"]
    assert mine == [
        ("identity.user_add", "admin"),
        ("identity.user_roles", "admin"),
        ("identity.user_passwd", "admin"),
        ("identity.user_disable", "admin"),
    ]
    refusals = await _ledger_entries(launcher, "identity.admin_refused", 4)
    assert [(e.person, e.result) for e in refusals] == [
        ("viewer", "not_admin"),
        ("", "not_logged_in"),
        ("admin", "last_admin"),
        ("admin", "last_admin"),
    ]
    every = await asyncio.to_thread(
        search, ledger_paths(launcher._settings.state_dir).db, limit=10_000
    )
    assert not any("carol-password" in str(e.parameters) for e in every)
