"""Certificate users' identity sessions: opened on the OPC UA gateway's word, bounded by the
identity service (never an account's name, never beyond mes or viewer), checked and ended like
any other session, and every opening and refusal ledgered."""

from __future__ import annotations

from cell import FakeClock, Role
from cell.approval import IdentityService
from tests.cell.approval.conftest import FakeLedger

THUMBPRINT = "ab" * 32


async def test_a_certificate_user_gets_a_session_jobs_can_resolve(
    identity: IdentityService, ledger: FakeLedger
) -> None:
    opened = await identity.open_certificate_session(
        "Line1-MES", Role.MES, THUMBPRINT, "opcua:10.1.2.3"
    )
    assert opened.ok and opened.session is not None
    session = await identity.check(opened.session.token)
    assert session is not None
    assert (session.username, session.roles) == ("line1-mes", frozenset({Role.MES}))
    assert identity.requester_roles("line1-mes") == frozenset({Role.MES})
    [entry] = [e for e in ledger.entries if e.action == "identity.certificate_session"]
    assert entry.person == "line1-mes"
    assert entry.parameters == {
        "thumbprint": THUMBPRINT,
        "terminal": "opcua:10.1.2.3",
        "role": "mes",
    }

    await identity.logout(opened.session.token)
    assert await identity.check(opened.session.token) is None
    assert ledger.actions("identity.logout") == ["identity.logout"]


async def test_a_certificate_cannot_act_as_an_account_or_above_mes(
    identity: IdentityService, ledger: FakeLedger
) -> None:
    as_operator = await identity.open_certificate_session("OP1", Role.MES, THUMBPRINT, "t")
    assert not as_operator.ok and "account of the identity store" in as_operator.reason
    as_admin = await identity.open_certificate_session("cell-x", Role.ADMIN, THUMBPRINT, "t")
    assert not as_admin.ok and "mes or viewer" in as_admin.reason
    assert ledger.actions("identity.certificate_session") == [
        "identity.certificate_session_refused",
        "identity.certificate_session_refused",
    ]
    assert identity.requester_roles("cell-x") is None
    assert identity.requester_roles("op1") == frozenset({Role.OPERATOR})


async def test_a_certificate_session_expires_like_a_login_and_refuses_when_unledgered(
    identity: IdentityService, ledger: FakeLedger, clock: FakeClock
) -> None:
    opened = await identity.open_certificate_session("line2-mes", Role.MES, THUMBPRINT, "t")
    assert opened.session is not None
    await clock.advance(16 * 60)  # past the 15 min inactivity limit
    assert await identity.check(opened.session.token) is None

    ledger.down = True
    refused = await identity.open_certificate_session("line3-mes", Role.MES, THUMBPRINT, "t")
    assert not refused.ok and "ledger" in refused.reason
