"""Open OPC UA password sessions are re-checked against their accounts: a disabled account or
changed roles end the session; a certificate session is not an account; an identity service
that does not answer ends nothing."""

from __future__ import annotations

import types
from typing import Any

from asyncua.crypto.permission_rules import UserRole
from asyncua.server.internal_session import SessionState

from cell import FakeClock, Role
from gateways.mes._accounts import end_revoked_sessions
from gateways.mes._sessions import _UaUser
from gateways.mes._users import MesUser


class _Session:
    def __init__(self, user: MesUser) -> None:
        self.user = _UaUser(role=UserRole.User, name=user.name, mes=user)
        self.state = SessionState.Activated
        self.closed_with: bool | None = None

    async def close_session(self, delete_subs: bool = True) -> None:
        self.state = SessionState.Closed
        self.closed_with = delete_subs


class _Accounts:
    def __init__(self, roles: dict[str, frozenset[Role]], down: frozenset[str] = frozenset()):
        self._roles, self._down = roles, down
        self.asked: list[str] = []

    async def account_roles(self, username: str) -> frozenset[Role]:
        self.asked.append(username)
        if username in self._down:
            raise ConnectionError("identity restarting")
        return self._roles.get(username, frozenset())


def _server(*sessions: _Session) -> Any:
    live = {index: session for index, session in enumerate(sessions)}
    return types.SimpleNamespace(iserver=types.SimpleNamespace(_external_sessions=live))


def _user(name: str, *roles: Role, via: str = "password") -> MesUser:
    return MesUser(name, frozenset(roles), via)  # type: ignore[arg-type]


async def test_only_sessions_whose_account_changed_are_ended() -> None:
    disabled = _Session(_user("mes", Role.MES))
    demoted = _Session(_user("line2", Role.MES))
    unchanged = _Session(_user("viewer", Role.VIEWER))
    also_unchanged = _Session(_user("viewer", Role.VIEWER))  # the same account, asked once
    certificate = _Session(_user("cell-mes", Role.MES, via="certificate"))
    unreachable = _Session(_user("line3", Role.MES))
    accounts = _Accounts(
        {
            # An operator role is not an OPC UA role: line2 keeps only viewer of what it had.
            "line2": frozenset({Role.VIEWER, Role.OPERATOR}),
            "viewer": frozenset({Role.VIEWER}),
        },
        down=frozenset({"line3"}),
    )
    server = _server(disabled, demoted, unchanged, also_unchanged, certificate, unreachable)

    ended = await end_revoked_sessions(server, accounts, FakeClock())

    assert ended == 2
    assert disabled.closed_with is True and demoted.closed_with is True
    for kept in (unchanged, also_unchanged, certificate, unreachable):
        assert kept.state is SessionState.Activated
    assert sorted(accounts.asked) == ["line2", "line3", "mes", "viewer"]


class _Identity(_Accounts):
    def __init__(self, live_tokens: set[str]) -> None:
        super().__init__({"mes": frozenset({Role.MES})})
        self.live = live_tokens

    async def check(self, token: str, touch: bool = True) -> object:
        return object() if token in self.live else None


async def test_a_session_whose_identity_session_ended_is_ended_too() -> None:
    kept = _Session(MesUser("mes", frozenset({Role.MES}), "password", identity_token="live"))
    expired = _Session(MesUser("mes", frozenset({Role.MES}), "password", identity_token="gone"))
    certificate = _Session(
        MesUser("cell-mes", frozenset({Role.MES}), "certificate", identity_token="forgotten")
    )
    identity = _Identity({"live"})

    ended = await end_revoked_sessions(_server(kept, expired, certificate), identity, FakeClock())

    assert ended == 2
    assert kept.state is SessionState.Activated
    assert expired.closed_with is True and certificate.closed_with is True
