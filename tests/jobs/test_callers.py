"""The jobs service takes the person behind a call from its identity session, never from the
name the relaying service writes; what does not resolve is refused and ledgered."""

from __future__ import annotations

from cell import Actor, AuditEntryDraft, FakeClock, Role, Session
from jobs._callers import UNRESOLVED_ACTION, CallerResolver


class _Identity:
    def __init__(self, sessions: dict[str, Session]) -> None:
        self._sessions = sessions
        self.checked: list[str] = []

    async def __call__(self, token: str) -> Session | None:
        self.checked.append(token)
        return self._sessions.get(token)


class _Ledger:
    def __init__(self) -> None:
        self.entries: list[AuditEntryDraft] = []

    async def __call__(self, draft: AuditEntryDraft) -> int:
        self.entries.append(draft)
        return len(self.entries)


def _resolver(*sessions: Session) -> tuple[CallerResolver, _Ledger]:
    ledger = _Ledger()
    identity = _Identity({s.token: s for s in sessions})
    return CallerResolver(identity, ledger, FakeClock()), ledger


MES = Session("mes", frozenset({Role.MES}), "tok-mes", 0)
VIEWER = Session("viewer", frozenset({Role.VIEWER}), "tok-viewer", 0)


async def test_the_person_is_the_sessions_and_the_session_goes_no_further() -> None:
    resolve, ledger = _resolver(MES)
    resolved = await resolve(Actor("gateways.mes", "", "opcua:x", session="tok-mes"), "submit")
    assert resolved == Actor("gateways.mes", "mes", "opcua:x")
    assert isinstance(resolved, Actor) and resolved.session == ""
    same = await resolve(Actor("gateways.mes", " MES ", "opcua:x", session="tok-mes"), "submit")
    assert same == Actor("gateways.mes", "mes", "opcua:x")
    assert ledger.entries == []


async def test_what_does_not_resolve_is_refused_and_ledgered() -> None:
    resolve, ledger = _resolver(MES, VIEWER)
    calls = {
        "no identity session": Actor("gateways.mes", "op1"),
        "not valid": Actor("gateways.mes", "op1", session="forged"),
        "but its identity session is 'mes'": Actor("gateways.mes", "op1", session="tok-mes"),
        "may not submit or steer": Actor("web", "viewer", session="tok-viewer"),
    }
    for expected, actor in calls.items():
        refused = await resolve(actor, "submit")
        assert isinstance(refused, str) and expected in refused, refused
    assert [e.action for e in ledger.entries] == [UNRESOLVED_ACTION] * 4
    assert [e.person for e in ledger.entries] == ["", "", "mes", "viewer"]
    assert ledger.entries[2].parameters["claimed_person"] == "op1"
    assert resolve.refused == 4


async def test_an_identity_service_that_cannot_answer_refuses_the_call() -> None:
    async def down(token: str) -> Session | None:
        raise ConnectionError("identity restarting")

    ledger = _Ledger()
    resolve = CallerResolver(down, ledger, FakeClock())
    refused = await resolve(Actor("web", "op1", session="tok"), "control")
    assert isinstance(refused, str) and "try again" in refused
    assert [e.parameters["method"] for e in ledger.entries] == ["control"]
