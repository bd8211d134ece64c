"""The typed facades over Cap'n Proto: every value survives the wire, both ways, in-process."""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass

import capnp
import pytest

from cell import (
    Actor,
    ApprovalDeskClient,
    ApprovalDeskServer,
    ApprovalRequestsClient,
    ApprovalRequestsServer,
    ApprovalState,
    CommandKind,
    CommandOutcome,
    HolderBinding,
    IdentityClient,
    IdentityServer,
    RemoteFailure,
    Role,
    Signature,
    schema,
)
from cell._authority import relayed_by
from cell.approval import ApprovalService, IdentityService
from tests.cell.approval.conftest import (
    Cell,
    FakeLedger,
    approve,
    estop_snapshot,
    run_request,
    safe_snapshot,
    settle,
)


@dataclass
class Clients:
    requests: ApprovalRequestsClient
    desk: ApprovalDeskClient
    identity: IdentityClient


@pytest.fixture
async def clients(
    approvals: ApprovalService, identity: IdentityService, ledger: FakeLedger
) -> AsyncIterator[Clients]:
    relay = HolderBinding("approvalRequests", "jobs", ledger, relays_for=relayed_by("jobs"))
    desk = HolderBinding("approvalDesk", "web", ledger)
    async with capnp.kj_loop():
        yield Clients(
            ApprovalRequestsClient(
                schema.approval.ApprovalRequests._new_client(
                    ApprovalRequestsServer(approvals, relay)
                )
            ),
            ApprovalDeskClient(
                schema.approval.ApprovalDesk._new_client(ApprovalDeskServer(approvals, desk))
            ),
            IdentityClient(schema.identity.Identity._new_client(IdentityServer(identity))),
        )


async def test_ask_sign_lease_run_through_the_wire(clients: Clients, cell: Cell) -> None:
    await cell.safety.publish(estop_snapshot(3))
    asked = await clients.requests.ask(run_request())
    assert asked.accepted and asked.ticket is not None and asked.approval_id.startswith("apr-")
    status = await asked.ticket.status()
    assert status.state is ApprovalState.PENDING and status.request == run_request()
    assert not status.safety_then.ok and status.safety_then == estop_snapshot(3)

    queue = await clients.desk.pending_with_safety()
    assert [r.approval_id for r in queue.records] == [asked.approval_id]
    assert queue.safety_now == estop_snapshot(3)
    assert await clients.desk.pending() == list(queue.records)
    assert await clients.desk.get(asked.approval_id) == status
    assert await clients.desk.get("apr-unknown") is None

    unsafe = await clients.desk.sign(asked.approval_id, approve("op2"))
    assert not unsafe.accepted and "safety is not ok" in unsafe.reason
    assert unsafe.record == status
    await cell.safety.publish(safe_snapshot(4))
    decision = await clients.desk.sign(asked.approval_id, approve("op2", comment="go"))
    assert decision.accepted and decision.record is not None
    assert decision.record.state is ApprovalState.APPROVED and decision.record.comment == "go"

    grant = await asked.ticket.lease()
    assert grant.granted and grant.reason == "approved by op2" and grant.lease is not None
    leases = await clients.desk.leases()
    assert len(leases) == 1 and leases[0].approver == "op2" and leases[0].program == 2
    assert await grant.lease.keep_alive()
    result = await grant.lease.run()
    assert result.outcome is CommandOutcome.ACCEPTED
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START]
    state = await grant.lease.state()
    assert state.alive and state.started and state.lease_id == leases[0].lease_id
    history = await clients.desk.history(5)
    assert [r.state for r in history] == [ApprovalState.EXECUTING]

    done, reason = await clients.desk.revoke_lease(
        leases[0].lease_id, Signature("sup1", "sup1-sim", "revoke", "test")
    )
    assert done and "revoked" in reason
    assert not await grant.lease.keep_alive()
    assert (await grant.lease.finish()).accepted
    again = await clients.requests.ticket(asked.approval_id)
    assert again is not None and (await again.status()).state is ApprovalState.EXECUTED
    assert await clients.requests.ticket("apr-unknown") is None


async def test_a_refused_request_has_no_ticket(clients: Clients) -> None:
    refused = await clients.requests.ask(run_request(program=77))
    assert not refused.accepted and refused.ticket is None and refused.approval_id == ""
    assert "program 77" in refused.reason


async def test_a_rejected_request_grants_no_lease(clients: Clients) -> None:
    asked = await clients.requests.ask(run_request())
    assert asked.ticket is not None
    rejected = await clients.desk.sign(
        asked.approval_id, Signature("op2", "op2-sim", "reject", "no parts")
    )
    assert rejected.accepted
    grant = await asked.ticket.lease()
    assert not grant.granted and grant.lease is None and grant.reason == "rejected by op2: no parts"
    await asked.ticket.cancel()  # too late to withdraw; harmless


async def test_login_check_logout_through_the_wire(clients: Clients) -> None:
    bad = await clients.identity.login("op1", "nope", "console-1")
    assert not bad.ok and bad.session is None and bad.reason == "wrong user name or password"
    good = await clients.identity.login("sup1", "sup1-sim", "console-1")
    assert good.ok and good.session is not None
    assert good.session.roles == frozenset({Role.SUPERVISOR})
    checked = await clients.identity.check(good.session.token)
    assert checked == good.session
    await clients.identity.logout(good.session.token)
    assert await clients.identity.check(good.session.token) is None
    assert await clients.identity.check("") is None


async def test_a_logins_source_and_its_lock_cross_the_wire(clients: Clients) -> None:
    for n in range(5):
        bad = await clients.identity.login("op1", f"guess{n}", "console-1", "http:10.0.0.66")
        assert not bad.ok and bad.retry_after_s == 0
    locked = await clients.identity.login("op1", "op1-sim", "console-1", "http:10.0.0.66")
    assert not locked.ok and locked.retry_after_s == 30
    assert locked.reason == "too many failed logins from this client; try again in 30 s"
    # The same account from another source logs in.
    assert (await clients.identity.login("op1", "op1-sim", "console-1", "http:10.0.0.7")).ok


async def test_a_failing_service_reaches_the_client_as_a_capability_error(
    clients: Clients, approvals: ApprovalService, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def broken(limit: int) -> list[object]:
        raise RuntimeError("database is locked")

    monkeypatch.setattr(approvals, "history", broken)
    with pytest.raises(RemoteFailure, match="database is locked"):
        await clients.desk.history(3)
    await settle()
    assert await clients.desk.pending() == []  # the service lives on


async def test_the_service_and_via_come_from_the_grant_and_a_forged_one_is_refused(
    clients: Clients, cell: Cell, ledger: FakeLedger
) -> None:
    # Through jobs' grant: a service it does not relay for, or a via it may not give, is forged.
    as_alarms = await clients.requests.ask(
        run_request(requester=Actor("alarms", "op1", "console-1"))
    )
    assert not as_alarms.accepted and "granted to jobs" in as_alarms.reason
    as_cli = await clients.requests.ask(run_request(via="cli"))
    assert not as_cli.accepted and "'via cli'" in as_cli.reason
    # An MES request relayed by jobs is labelled as the MES's, whatever `via` was left out.
    mes = await clients.requests.ask(
        run_request(requester=Actor("gateways.mes", "mes", "opcua:x"), via="")
    )
    assert mes.accepted and mes.ticket is not None
    assert (await mes.ticket.status()).request.via == "mes"
    forged = [e for e in ledger.entries if e.action == "actor.forged"]
    assert [e.parameters["claimed_service"] for e in forged] == ["alarms", "via cli"]
    assert {e.parameters["real_service"] for e in forged} == {"jobs"}

    # A signature is recorded as given through the desk's holder.
    await clients.desk.sign(mes.approval_id, approve("op2"))
    signed = [e for e in ledger.entries if e.action.startswith("approval.approve")]
    assert signed and signed[-1].parameters["signed_via"] == "web"
