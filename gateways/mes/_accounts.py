"""The account re-check: OPC UA sessions end when their account no longer allows them.

A password session is authorised once, at activation, but lives in this process; every
`ACCOUNT_CHECK_S` each one is checked against its account (`identity.account_roles`), and one
whose account was disabled or whose OPC UA roles changed is closed and ledgered.
"""

from __future__ import annotations

import logging

from asyncua import Server
from asyncua.server.internal_session import SessionState

from cell import Clock, Role
from cell._waits import within
from gateways.mes._securityledger import Recorder, _Ledger
from gateways.mes._sessions import _mes_user_of
from gateways.mes._users import LOGIN_TIMEOUT_S, OPCUA_ROLES, IdentityPort, MesUser

log = logging.getLogger(__name__)

# How often open password sessions are checked against their account (disabled, roles).
ACCOUNT_CHECK_S = 5.0


async def follow_accounts(
    server: Server, identity: IdentityPort, clock: Clock, record: Recorder | None = None
) -> None:
    """Every `ACCOUNT_CHECK_S`, end the OPC UA sessions whose account no longer holds what it
    logged in with (`end_revoked_sessions`); runs until cancelled."""
    ledger = _Ledger(record, clock)
    while True:
        await clock.sleep(ACCOUNT_CHECK_S)
        await end_revoked_sessions(server, identity, clock, ledger)


async def end_revoked_sessions(
    server: Server, identity: IdentityPort, clock: Clock, ledger: _Ledger | None = None
) -> int:
    """End every OPC UA session whose account was disabled or whose OPC UA roles changed, and
    every one whose kept identity session ended; how many were ended.

    Disabling an account ends its identity sessions at once, but an OPC UA session lives in
    this process and was authorised once, at activation. While the identity service does not
    answer, sessions are kept (and it is logged): a check that cannot be made ends nothing.
    A kept identity session (the one the jobs and alarm services resolve the person from) is
    checked with `touch`, so it lives as long as its OPC UA session is open, up to its absolute
    expiry; once it has ended (expired, or the identity service restarted and forgot a
    certificate user's) the OPC UA session is closed, and the client's reconnect opens a new one.
    """
    sessions = list(getattr(server.iserver, "_external_sessions", {}).values())
    roles_now: dict[str, frozenset[Role]] = {}
    ended = 0
    for session in sessions:
        user = _mes_user_of(getattr(session, "user", None))
        if user is None or session.state == SessionState.Closed:
            continue
        why = ""
        if user.via == "password":
            # The account first: disabling it also ends its identity session, and the ledger
            # should say the account was disabled, not only that the session is gone.
            if user.name not in roles_now:
                try:
                    roles = await within(clock, LOGIN_TIMEOUT_S, identity.account_roles(user.name))
                except Exception as err:
                    log.warning("cannot re-check the OPC UA account %r now: %s", user.name, err)
                    continue
                roles_now[user.name] = roles & OPCUA_ROLES
            if roles_now[user.name] != user.roles:
                why = (
                    "disabled or without an OPC UA role"
                    if not roles_now[user.name]
                    else "roles changed"
                )
        why = why or await _why_identity_ended(identity, clock, user)
        if not why:
            continue
        log.warning(
            "ending the OPC UA session of %s: the account is %s",
            user.name,
            why,
            extra={"user": user.name, "terminal": user.terminal},
        )
        await session.close_session(True)
        ended += 1
        if ledger is not None:
            await ledger.note(
                "opcua.session_ended",
                "ok",
                person=user.name,
                parameters={"reason": why, "terminal": user.terminal},
            )
    return ended


async def _why_identity_ended(identity: IdentityPort, clock: Clock, user: MesUser) -> str:
    """Why the user's kept identity session no longer holds, or "" (also when it cannot be
    checked now: a check that cannot be made ends nothing)."""
    if not user.identity_token:
        return ""
    try:
        session = await within(clock, LOGIN_TIMEOUT_S, identity.check(user.identity_token))
    except Exception as err:
        log.warning("cannot re-check the identity session of %r now: %s", user.name, err)
        return ""
    return "without an identity session now (it expired or ended)" if session is None else ""
