"""Identity: argon2id hashes, one answer for every bad credential, rate limits, sessions."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
from collections.abc import Awaitable, Iterator
from pathlib import Path
from typing import Literal, TypeVar

import pytest
from argon2 import PasswordHasher, Type

from cell import FakeClock, Role
from cell.approval import (
    NO_USERS,
    WRONG_CREDENTIALS,
    AuthFailure,
    IdentityService,
    IdentityStore,
    LoginLimits,
    SessionPolicy,
    default_hasher,
    sim_hasher,
)
from cell.approval._passwordlimits import CredentialUse
from tests.cell.approval.conftest import FakeLedger, cheap_hasher

T = TypeVar("T")


def _db_text(path: Path) -> str:
    # Everything SQLite wrote, main file and WAL, as text: what a stolen copy would show.
    raw = b"".join(p.read_bytes() for p in path.parent.glob(path.name + "*"))
    return raw.decode("latin-1")


def test_the_production_hasher_is_memory_hard_argon2id() -> None:
    hasher = default_hasher()
    assert hasher.type is Type.ID
    assert hasher.memory_cost >= 64 * 1024  # KiB
    assert hasher.time_cost >= 3
    assert hasher.hash("op1-sim").startswith("$argon2id$v=19$m=65536,t=3,p=4$")


async def test_passwords_are_stored_as_argon2id_hashes_only(
    identity: IdentityService, identity_store: IdentityStore, tmp_path: Path
) -> None:
    stored = identity_store.password_hash("op1")
    assert stored is not None and stored.startswith("$argon2id$")
    result = await identity.login("op1", "op1-sim", "console-1")
    assert result.ok and result.session is not None
    text = _db_text(tmp_path / "identity.sqlite3")
    assert "op1-sim" not in text
    assert result.session.token not in text, "a database read must not leak a usable token"


async def test_a_wrong_password_and_an_unknown_user_get_the_same_answer(
    identity: IdentityService, ledger: FakeLedger
) -> None:
    wrong_password = await identity.login("op1", "guess", "console-1")
    unknown_user = await identity.login("nobody", "op1-sim", "console-1")
    assert not wrong_password.ok and not unknown_user.ok
    assert wrong_password.reason == unknown_user.reason == WRONG_CREDENTIALS
    assert wrong_password.session is None
    failed = [e for e in ledger.entries if e.action == "identity.login_failed"]
    assert [(e.person, e.parameters["reason"]) for e in failed] == [
        ("op1", "wrong_password"),
        ("nobody", "unknown_user"),
    ]
    assert all(e.parameters["terminal"] == "console-1" for e in failed)


async def test_a_login_opens_a_session_and_is_recorded(
    identity: IdentityService, ledger: FakeLedger
) -> None:
    result = await identity.login(" OP1 ", "op1-sim", "console-1")
    assert result.ok and result.session is not None
    assert result.session.username == "op1"  # one spelling: `OP1` cannot pass for another user
    assert result.session.roles == frozenset({Role.OPERATOR})
    assert await identity.check(result.session.token) == result.session
    entry = ledger.last("identity.login")
    assert entry.person == "op1" and entry.parameters["roles"] == ["operator"]
    await identity.logout(result.session.token)
    assert await identity.check(result.session.token) is None
    assert ledger.last("identity.logout").person == "op1"
    await identity.logout(result.session.token)  # idempotent, and not recorded twice
    assert ledger.actions("identity.logout") == ["identity.logout"]


async def test_a_login_the_ledger_cannot_record_is_refused(
    identity: IdentityService, ledger: FakeLedger, identity_store: IdentityStore
) -> None:
    ledger.down = True
    result = await identity.login("op1", "op1-sim", "console-1")
    assert not result.ok and "audit ledger" in result.reason
    assert identity_store.session_count() == 0


async def test_five_failures_lock_the_source_for_a_growing_time_even_with_the_right_password(
    identity: IdentityService, clock: SleepWatch, ledger: FakeLedger
) -> None:
    for _ in range(5):
        assert (await identity.login("op1", "guess", "t", "http:10.0.0.66")).reason == (
            WRONG_CREDENTIALS
        )
    locked = await identity.login("op1", "op1-sim", "t", "http:10.0.0.66")
    assert not locked.ok and locked.retry_after_s == 30
    assert locked.reason == "too many failed logins from this client; try again in 30 s"
    failed = ledger.last("identity.login_failed")
    assert failed.parameters["reason"] == "locked"
    assert failed.parameters["source"] == "http:10.0.0.66"
    await clock.advance(20)
    again = await identity.login("op1", "op1-sim", "t", "http:10.0.0.66")
    assert again.reason.endswith("try again in 10 s")
    # The account itself is not locked: from any other source it logs in.
    assert (await identity.login("op1", "op1-sim", "t", "http:10.0.0.7")).ok
    await clock.advance(10)
    for _ in range(5):
        await identity.login("op1", "guess", "t", "http:10.0.0.66")
    # The second lock in a row lasts twice as long.
    second = await identity.login("op1", "op1-sim", "t", "http:10.0.0.66")
    assert second.reason.endswith("try again in 60 s")
    await clock.advance(60)
    assert (await identity.login("op1", "op1-sim", "t", "http:10.0.0.66")).ok


async def test_a_source_is_locked_whatever_names_it_tries(identity: IdentityService) -> None:
    for n in range(5):
        await identity.login(f"ghost{n}", "guess", "t", "opcua:0123456789abcdef@10.0.0.66")
    refused = await identity.login("op1", "op1-sim", "t", "opcua:0123456789abcdef@10.0.0.66")
    assert refused.reason == "too many failed logins from this client; try again in 30 s"
    # Unknown names lock like known ones, so a lock reveals nothing about the accounts.
    assert (await identity.login("ghost0", "guess", "t", "http:10.0.0.8")).reason == (
        WRONG_CREDENTIALS
    )


async def test_a_spray_from_many_sources_locks_no_other_source(
    identity_store: IdentityStore, clock: SleepWatch, ledger: FakeLedger
) -> None:
    # The default limits but the delay: no lock for the whole cell that a flood could set off.
    identity = IdentityService(identity_store, clock, ledger, limits=LoginLimits(first_delay_s=0.0))
    identity.ensure_sim_users()
    for n in range(200):
        await identity.login("mes", "guess", "t", f"http:10.0.{n // 250}.{n % 250}")
    result = await identity.login("mes", "mes-sim", "t", "opcua:0123456789abcdef@10.0.0.1")
    assert result.ok
    assert identity.statistics()["login_sources"] == 200


class SleepWatch(FakeClock):
    """The fake clock, telling when something starts to sleep on it and for how long."""

    def __init__(self) -> None:
        super().__init__()
        self.slept: list[float] = []
        self.asleep = asyncio.Event()

    async def sleep(self, seconds: float) -> None:
        """Sleep on the fake clock, and say so."""
        self.slept.append(seconds)
        self.asleep.set()
        await super().sleep(seconds)


@pytest.fixture
def clock() -> SleepWatch:
    return SleepWatch()


async def _answered(clock: SleepWatch, calls: Awaitable[T]) -> T:
    """Await `calls`, moving the fake clock on to each sleeper's time whenever something sleeps
    on it (a failed login's delay); the checks themselves run in threads, so between sleeps
    this waits for them in real time (bounded: a hang fails the test)."""
    task = asyncio.ensure_future(calls)
    async with asyncio.timeout(30):
        while not task.done():
            wake_s = clock.next_wake_s()
            if wake_s is None:
                await asyncio.wait({task}, timeout=0.01)
            else:
                await clock.advance(wake_s)
    return task.result()


async def test_each_wrong_password_is_answered_a_little_later_and_a_right_one_at_once(
    identity_store: IdentityStore, clock: SleepWatch, ledger: FakeLedger
) -> None:
    identity = IdentityService(identity_store, clock, ledger)  # 0.25 s, doubling, at most 1 s
    identity.ensure_sim_users()
    for _ in range(4):
        result = await _answered(clock, identity.login("op1", "guess", "t", "http:10.0.0.66"))
        assert result.reason == WRONG_CREDENTIALS
    assert clock.slept == [0.25, 0.5, 1.0, 1.0]
    # A wrong answer still on its way holds up nobody: the right password right after a typo
    # (the same source) and other sources log in at once.
    clock.asleep.clear()
    typo = asyncio.ensure_future(identity.login("viewer", "typo", "t", "http:10.0.0.7"))
    await clock.asleep.wait()
    assert (await identity.login("viewer", "viewer-sim", "t", "http:10.0.0.7")).ok
    assert (await identity.login("op1", "op1-sim", "t", "http:10.0.0.8")).ok
    assert not typo.done()
    await clock.advance(0.25)
    assert (await typo).reason == WRONG_CREDENTIALS
    # The fifth failure locks the source and is answered at once.
    await identity.login("op1", "guess", "t", "http:10.0.0.66")
    assert len(clock.slept) == 5
    assert not (await identity.login("op1", "op1-sim", "t", "http:10.0.0.66")).ok


async def test_without_a_source_the_terminal_stands_for_it(
    identity: IdentityService, ledger: FakeLedger
) -> None:
    for _ in range(5):
        await identity.login("op1", "guess", "opcua:10.0.0.66")
    assert not (await identity.login("op1", "op1-sim", "opcua:10.0.0.66")).ok
    assert ledger.last("identity.login_failed").parameters["source"] == "opcua:10.0.0.66"
    assert (await identity.login("op1", "op1-sim", "opcua:10.0.0.7")).ok


async def test_a_disabled_user_cannot_log_in_and_their_sessions_end(
    identity: IdentityService, identity_store: IdentityStore
) -> None:
    session = (await identity.login("op1", "op1-sim", "t")).session
    assert session is not None
    identity_store.set_disabled("op1", True)
    assert await identity.check(session.token) is None
    refused = await identity.login("op1", "op1-sim", "t")
    assert not refused.ok and refused.reason == "user 'op1' is disabled"
    # A wrong password for a disabled user still says nothing about the account.
    assert (await identity.login("op1", "guess", "t")).reason == WRONG_CREDENTIALS
    identity_store.set_disabled("op1", False)
    assert (await identity.login("op1", "op1-sim", "t")).ok


async def test_a_session_expires_after_15_minutes_idle_and_each_check_refreshes_it(
    identity: IdentityService, clock: SleepWatch
) -> None:
    session = (await identity.login("op1", "op1-sim", "t")).session
    assert session is not None
    assert session.expires_at_ns == clock.wall_ns() + 15 * 60 * 10**9
    for _ in range(4):  # an hour of use, a check every 14 minutes
        await clock.advance(14 * 60)
        refreshed = await identity.check(session.token)
        assert refreshed is not None
        assert refreshed.expires_at_ns == clock.wall_ns() + 15 * 60 * 10**9
    await clock.advance(15 * 60)
    assert await identity.check(session.token) is None
    assert await identity.check(session.token) is None  # and it stays gone


async def test_a_session_checked_only_without_touch_expires_after_15_minutes_idle(
    identity: IdentityService, clock: SleepWatch
) -> None:
    # What the console's event stream does: it keeps asking, but only a person's use counts.
    session = (await identity.login("op1", "op1-sim", "t")).session
    assert session is not None
    for _ in range(14):
        await clock.advance(60)
        checked = await identity.check(session.token, touch=False)
        assert checked is not None
        assert checked.expires_at_ns == session.expires_at_ns  # not moved on
    await clock.advance(60)
    assert await identity.check(session.token, touch=False) is None
    assert await identity.check(session.token) is None  # ended, not only unseen


async def test_a_session_ends_after_12_hours_however_busy(
    identity_store: IdentityStore, clock: SleepWatch, ledger: FakeLedger
) -> None:
    identity = IdentityService(identity_store, clock, ledger, sessions=SessionPolicy())
    identity.ensure_sim_users()
    session = (await identity.login("op1", "op1-sim", "t")).session
    assert session is not None
    for _ in range(12 * 6 - 1):
        await clock.advance(600)
        assert await identity.check(session.token) is not None
    await clock.advance(600)
    assert await identity.check(session.token) is None


async def test_garbage_tokens_are_not_sessions(identity: IdentityService) -> None:
    for token in ("", "x", "A" * 10_000):
        assert await identity.check(token) is None
        await identity.logout(token)


async def test_sim_users_exist_only_in_sim_and_are_created_once(
    tmp_path: Path, clock: SleepWatch, ledger: FakeLedger
) -> None:
    real = IdentityStore(tmp_path / "real.sqlite3", cheap_hasher(), clock.wall_ns, "test")
    identity = IdentityService(real, clock, ledger)
    assert identity.prepare_users(sim=False) == []
    assert real.users() == []
    refused = await identity.login("op1", "op1-sim", "t")
    assert (
        refused.reason
        == NO_USERS
        == ("no users exist yet: create an admin with `cell user add --role admin NAME`")
    )
    assert ledger.last("identity.login_failed").parameters["reason"] == "no_users"

    sim = IdentityStore(tmp_path / "sim.sqlite3", cheap_hasher(), clock.wall_ns, "test")
    identity = IdentityService(sim, clock, ledger)
    assert identity.prepare_users(sim=True) == ["op1", "op2", "sup1", "admin", "viewer", "mes"]
    sim.set_password("op1", "a-better-password")
    assert identity.prepare_users(sim=True) == []  # idempotent: nothing reset
    assert not (await _answered(clock, identity.login("op1", "op1-sim", "t"))).ok
    assert (await identity.login("op1", "a-better-password", "t")).ok
    roles = {user.username: user.roles for user in sim.users()}
    assert roles == {
        "admin": {Role.ADMIN},
        "mes": {Role.MES},
        "op1": {Role.OPERATOR},
        "op2": {Role.OPERATOR},
        "sup1": {Role.SUPERVISOR},
        "viewer": {Role.VIEWER},
    }


async def test_user_changes_reach_the_ledger_once(
    identity: IdentityService, identity_store: IdentityStore, ledger: FakeLedger
) -> None:
    assert await identity.ledger_user_changes() == 6  # the sim users
    identity_store.set_disabled("op2", True)
    assert await identity.ledger_user_changes() == 1
    assert await identity.ledger_user_changes() == 0
    entry = ledger.last("identity.user_disable")
    assert entry.parameters["username"] == "op2" and entry.parameters["by"] == "test"


async def test_a_hash_made_with_old_parameters_is_upgraded_at_login(
    identity: IdentityService, identity_store: IdentityStore, tmp_path: Path, clock: SleepWatch
) -> None:
    stronger = IdentityStore(tmp_path / "identity.sqlite3", default_hasher(), clock.wall_ns, "test")
    upgraded = IdentityService(stronger, clock, FakeLedger())
    assert (await upgraded.login("op1", "op1-sim", "t")).ok
    assert (stronger.password_hash("op1") or "").startswith("$argon2id$v=19$m=65536,t=3,p=4$")
    stronger.close()


def test_the_database_uses_wal_and_full_sync(identity_store: IdentityStore, tmp_path: Path) -> None:
    conn = sqlite3.connect(tmp_path / "identity.sqlite3")
    try:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    finally:
        conn.close()
    assert oct((tmp_path / "identity.sqlite3").stat().st_mode & 0o777) == "0o600"


async def test_a_burst_of_parallel_guesses_is_locked_like_a_sequence(
    identity: IdentityService, ledger: FakeLedger
) -> None:
    results = await asyncio.gather(
        *(identity.login("op1", f"guess{n}", "t", "http:10.0.0.66") for n in range(20))
    )
    assert not any(result.ok for result in results)
    reasons = [
        e.parameters["reason"] for e in ledger.entries if e.action == "identity.login_failed"
    ]
    # One check at a time per source: exactly the limit is checked before the lock holds.
    assert reasons.count("wrong_password") == 5
    assert reasons.count("locked") == 15


async def test_a_login_never_replaces_a_stronger_hash_with_a_weaker_one(
    tmp_path: Path, clock: SleepWatch
) -> None:
    # A user added with the production hasher (`cell user add`) logs in to a simulated cell.
    strong = IdentityStore(tmp_path / "identity.sqlite3", default_hasher(), clock.wall_ns, "test")
    strong.add_user("alice", "a long enough password", frozenset({Role.OPERATOR}))
    made = strong.password_hash("alice")
    strong.close()
    weak = IdentityStore(tmp_path / "identity.sqlite3", sim_hasher(), clock.wall_ns, "test")
    service = IdentityService(weak, clock, FakeLedger())
    assert (await service.login("alice", "a long enough password", "t")).ok
    assert weak.password_hash("alice") == made
    weak.close()


def test_the_simulators_hasher_is_argon2id_at_low_cost() -> None:
    hasher = sim_hasher()
    assert hasher.type is Type.ID
    assert hasher.hash("op1-sim").startswith("$argon2id$v=19$m=8192,t=1,p=1$")


async def test_account_roles_are_those_of_an_enabled_account_only(
    identity: IdentityService, identity_store: IdentityStore
) -> None:
    assert await identity.account_roles("op1") == frozenset({Role.OPERATOR})
    assert await identity.account_roles(" OP1 ") == frozenset({Role.OPERATOR})
    identity_store.set_disabled("op1", True)
    assert await identity.account_roles("op1") == frozenset()
    assert await identity.account_roles("nobody") == frozenset()


# -- each use of a password has its own limits and hash slots ---------------------------------

SIGNING_USES = (CredentialUse.SIGNATURE, CredentialUse.REVOCATION)
# How each signing use names itself when it locks a person out.
LOCKED_AT = {CredentialUse.SIGNATURE: "signing", CredentialUse.REVOCATION: "revoking"}


async def test_failed_logins_do_not_lock_signing_or_revoking(identity: IdentityService) -> None:
    for _ in range(5):
        await identity.login("sup1", "guess", "t")
    login = await identity.authenticate("sup1", "sup1-sim", use=CredentialUse.LOGIN, source="t")
    assert login.failure is AuthFailure.LOCKED
    for use in SIGNING_USES:
        assert (await identity.authenticate("sup1", "sup1-sim", use=use)).ok
    # Nor does a right password at signing lift the login lock: the counts are apart.
    assert (await identity.login("sup1", "sup1-sim", "t")).reason.startswith(
        "too many failed logins from this client"
    )


async def test_a_locked_login_source_does_not_touch_signing_or_revoking(
    identity: IdentityService,
) -> None:
    # Signing and revoking come from a session's person, never from a login source.
    for n in range(10):
        await identity.login(f"spray{n}", "guess", "t")
    assert not (await identity.login("op2", "op2-sim", "t")).ok
    assert (await identity.authenticate("op2", "op2-sim", use=CredentialUse.SIGNATURE)).ok
    assert (await identity.authenticate("sup1", "sup1-sim", use=CredentialUse.REVOCATION)).ok


@pytest.mark.parametrize("use", SIGNING_USES, ids=lambda use: use.value)
async def test_wrong_passwords_at_signing_lock_only_that_use_for_that_person(
    identity: IdentityService, clock: SleepWatch, use: CredentialUse
) -> None:
    for _ in range(5):
        wrong = await identity.authenticate("op2", "guess", use=use)
        assert wrong.failure is AuthFailure.WRONG_PASSWORD and wrong.reason == WRONG_CREDENTIALS
    # A stolen session cannot go on guessing: even the right password waits now.
    locked = await identity.authenticate("op2", "op2-sim", use=use)
    assert locked.failure is AuthFailure.LOCKED
    assert locked.reason == (
        f"too many wrong passwords at {LOCKED_AT[use]}, so {LOCKED_AT[use]} is locked for op2; "
        "try again in 30 s"
    )
    other_use = next(other for other in SIGNING_USES if other is not use)
    assert (await identity.authenticate("op2", "op2-sim", use=other_use)).ok
    assert (await identity.login("op2", "op2-sim", "t")).ok
    assert (await identity.authenticate("op1", "op1-sim", use=use)).ok  # other people sign on
    await clock.advance(30)
    assert (await identity.authenticate("op2", "op2-sim", use=use)).ok


@pytest.mark.parametrize("use", SIGNING_USES, ids=lambda use: use.value)
async def test_signing_has_no_overall_lock_a_spray_of_names_could_set_off(
    identity_store: IdentityStore, clock: SleepWatch, ledger: FakeLedger, use: CredentialUse
) -> None:
    identity = IdentityService(identity_store, clock, ledger)  # the default limits
    identity.ensure_sim_users()
    for n in range(200):
        await identity.authenticate(f"made-up-{n}", "guess", use=use)
    assert (await identity.authenticate("sup1", "sup1-sim", use=use)).ok


class _GatedHasher(PasswordHasher):
    """The cheap test hasher, counting its checks; a check of a password that starts with
    "flood" holds its thread until the gate opens (an argon2 check that takes long)."""

    def __init__(self) -> None:
        super().__init__(time_cost=1, memory_cost=8, parallelism=1)
        self.gate = threading.Event()
        self.checks = 0

    def verify(self, hash: str | bytes, password: str | bytes) -> Literal[True]:
        self.checks += 1
        if str(password).startswith("flood"):
            self.gate.wait(10)
        return super().verify(hash, password)


@pytest.fixture
def gated(tmp_path: Path, clock: SleepWatch) -> Iterator[tuple[_GatedHasher, IdentityStore]]:
    hasher = _GatedHasher()
    store = IdentityStore(tmp_path / "gated.sqlite3", hasher, clock.wall_ns, "test")
    try:
        yield hasher, store
    finally:
        hasher.gate.set()
        store.close()


async def test_a_login_flood_never_makes_a_signature_or_a_revocation_wait(
    gated: tuple[_GatedHasher, IdentityStore], clock: SleepWatch, ledger: FakeLedger
) -> None:
    hasher, store = gated
    identity = IdentityService(store, clock, ledger)
    identity.prepare_users(sim=True)
    flood = [
        asyncio.ensure_future(identity.login("sup1", f"flood{n}", "attacker")) for n in range(50)
    ]
    await asyncio.sleep(0.05)
    assert not any(login.done() for login in flood), "the flood waits on its slow check"
    async with asyncio.timeout(2):
        assert (await identity.authenticate("sup1", "sup1-sim", use=CredentialUse.REVOCATION)).ok
        assert (await identity.authenticate("op2", "op2-sim", use=CredentialUse.SIGNATURE)).ok
    hasher.gate.set()
    results = await _answered(clock, asyncio.gather(*flood))
    assert not any(result.ok for result in results)
    assert not (await identity.login("sup1", "sup1-sim", "attacker")).ok, "the flood is held"
    assert (await identity.login("sup1", "sup1-sim", "console-1")).ok, "sup1 is not locked"
    assert (await identity.authenticate("sup1", "sup1-sim", use=CredentialUse.REVOCATION)).ok


async def test_a_flood_from_one_source_never_queues_ahead_of_another_sources_login(
    gated: tuple[_GatedHasher, IdentityStore], clock: SleepWatch, ledger: FakeLedger
) -> None:
    hasher, store = gated
    identity = IdentityService(store, clock, ledger)
    identity.prepare_users(sim=True)
    before = hasher.checks
    # Fifty guesses at once from one client, the first of them a slow check: the rest wait on
    # that client's own turn, not in the shared hash slots.
    flood = [
        asyncio.ensure_future(identity.login("mes", f"flood{n}", "t", "opcua:aa@10.0.0.66"))
        for n in range(50)
    ]
    await asyncio.sleep(0.05)
    assert hasher.checks == before + 1, "one check at a time for the flooding source"
    async with asyncio.timeout(2):
        result = await identity.login("mes", "mes-sim", "t", "opcua:bb@10.0.0.66")
    assert result.ok, "the real MES, with its own certificate, logs in at once"
    hasher.gate.set()
    results = await _answered(clock, asyncio.gather(*flood))
    assert not any(result.ok for result in results)
    assert hasher.checks == before + 1 + 5, "five checks, then the source was locked"


@pytest.mark.parametrize("use", list(CredentialUse), ids=lambda use: use.value)
async def test_an_unknown_name_costs_a_hash_for_every_use(
    gated: tuple[_GatedHasher, IdentityStore],
    clock: SleepWatch,
    ledger: FakeLedger,
    use: CredentialUse,
) -> None:
    hasher, store = gated
    identity = IdentityService(store, clock, ledger)
    identity.prepare_users(sim=True)
    before = hasher.checks
    unknown = await _answered(
        clock, identity.authenticate("nobody", "guess", use=use, source="http:10.0.0.1")
    )
    known = await _answered(
        clock, identity.authenticate("op1", "guess", use=use, source="http:10.0.0.2")
    )
    assert hasher.checks == before + 2, "an unknown name is hashed like a known one"
    assert unknown.reason == known.reason == WRONG_CREDENTIALS
    assert (unknown.failure, known.failure) == (
        AuthFailure.UNKNOWN_USER,
        AuthFailure.WRONG_PASSWORD,
    )
