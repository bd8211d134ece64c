"""Holder binding: the service a call comes through is the grant's, and a forged one is refused
and ledgered (cell._binding)."""

from __future__ import annotations

import pytest

from cell import FORGED_ACTION, Actor, AuditEntryDraft, HolderBinding


class _Ledger:
    def __init__(self, down: bool = False) -> None:
        self.entries: list[AuditEntryDraft] = []
        self.down = down

    async def __call__(self, draft: AuditEntryDraft) -> int:
        if self.down:
            raise ConnectionError("ledger unreachable (test)")
        self.entries.append(draft)
        return len(self.entries)


async def test_an_empty_or_matching_service_is_the_holders() -> None:
    ledger = _Ledger()
    binding = HolderBinding("jobOrders", "gateways.mes", ledger)
    assert await binding.bind(Actor("", "mes"), "submit") == Actor("gateways.mes", "mes")
    assert await binding.bind(Actor("gateways.mes", "mes"), "submit") == Actor(
        "gateways.mes", "mes"
    )
    assert ledger.entries == []


async def test_a_forged_service_is_refused_and_ledgered_with_the_claimed_and_real_service() -> None:
    ledger = _Ledger()
    binding = HolderBinding("jobOrders", "gateways.mes", ledger)
    refused = await binding.bind(Actor("web", "op1", "10.0.0.5/abc"), "submit")
    assert isinstance(refused, str)
    assert "granted to gateways.mes" in refused and "'web'" in refused
    assert "audit ledger" in refused
    [entry] = ledger.entries
    assert entry.action == FORGED_ACTION == "actor.forged"
    assert entry.result == "refused"
    assert entry.person == "op1"
    assert entry.parameters == {
        "capability": "jobOrders",
        "method": "submit",
        "claimed_service": "web",
        "real_service": "gateways.mes",
        "terminal": "10.0.0.5/abc",
    }
    assert binding.forgeries == 1


async def test_a_forgery_is_refused_even_when_the_ledger_is_down() -> None:
    binding = HolderBinding("alarmActions", "gateways.mes", _Ledger(down=True))
    assert isinstance(await binding.bind(Actor("web", "op1"), "act"), str)


async def test_a_relay_may_name_only_the_services_it_relays_for() -> None:
    ledger = _Ledger()
    binding = HolderBinding(
        "approvalRequests", "jobs", ledger, relays_for=frozenset({"web", "gateways.mes"})
    )
    assert await binding.bind(Actor("web", "op1"), "ask") == Actor("web", "op1")
    assert isinstance(await binding.bind(Actor("cell.approval", "op1"), "ask"), str)
    assert [e.parameters["claimed_service"] for e in ledger.entries] == ["cell.approval"]


async def test_a_forged_stop_is_carried_out_under_the_holders_name_and_ledgered() -> None:
    ledger = _Ledger()
    binding = HolderBinding("stop", "gateways.mes", ledger)
    corrected = await binding.correct(Actor("web", "op1", "t"), "stop")
    assert corrected == Actor("gateways.mes", "op1", "t")
    [entry] = ledger.entries
    assert entry.result == "carried out as gateways.mes"
    assert await binding.correct(Actor("", "x"), "stop") == Actor("gateways.mes", "x")
    assert len(ledger.entries) == 1


def test_a_binding_needs_a_service_name() -> None:
    with pytest.raises(ValueError, match="bound to a service name"):
        HolderBinding("stop", "", _Ledger())


def test_the_session_is_never_shown_or_compared() -> None:
    actor = Actor("web", "op1", "t", session="secret-token")
    assert "secret-token" not in repr(actor)
    assert actor == Actor("web", "op1", "t")
