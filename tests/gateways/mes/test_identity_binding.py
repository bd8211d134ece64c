"""Identity bound by the service that acts, in a real cell (issue 11, point 5).

Through the MES gateway's own grants (as code inside that process would hold them) a call that
names the web and op1 is refused by jobs, by the alarm service and by the approval service's
lease desk, and every refusal is in the ledger; a person must come with an identity session,
which jobs resolves itself. Over OPC UA (a real asyncua client) a stored job names gateways.mes
and the MES account, whoever the job calls claim to be.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest

from cell import (
    FORGED_ACTION,
    ActionRefusal,
    Actor,
    AlarmAction,
    AlarmActionsClient,
    JobOrdersClient,
    Refusal,
    StopClient,
    schema,
)
from cell._jobtypes import JobOrder
from cell._launcher import Launcher
from cell.audit import LedgerRecord, ledger_paths, search
from tests.cell_flow import ledger
from tests.conftest import RunningCell, wait_for
from tests.gateways.mes.mes_support import RS_OK, connect, eventually, job_order, return_status
from tests.identity_support import logged_in

pytestmark = pytest.mark.timeout(120)

# What code inside gateways.mes would send to pass its calls off as an operator's at the console.
FORGED = Actor(service="web", person="op1", terminal="10.0.0.7/console")


async def _mes_cap(launcher: Launcher, capability: str) -> Any:
    await launcher.wait_up("gateways.mes", 30)
    wrapper = await launcher._wrap_grant("gateways.mes", capability, wait=True)
    return schema.CAPABILITY_INTERFACES[capability]._new_client(wrapper)


async def _ledgered(
    launcher: Launcher, action: str, source: str, count: int = 1, timeout_s: float = 5.0
) -> list[LedgerRecord]:
    db = ledger_paths(launcher._settings.state_dir).db
    deadline = time.monotonic() + timeout_s
    while True:
        records = search(db, action_prefix=action, source=source, limit=100)
        if len(records) >= count or time.monotonic() > deadline:
            return records
        await asyncio.sleep(0.05)


async def test_a_forged_web_actor_through_the_mes_grants_is_refused_and_ledgered(
    launcher: Launcher,
) -> None:
    orders = JobOrdersClient(await _mes_cap(launcher, "jobOrders"))
    alarms = AlarmActionsClient(await _mes_cap(launcher, "alarmActions"))
    # Even with op1's real console session, the MES's grant is not the web's.
    op1_at_console = await logged_in(launcher)
    forged = Actor(FORGED.service, FORGED.person, FORGED.terminal, session=op1_at_console.session)

    stored = await orders.submit(
        forged, JobOrder(job_order_id="FORGED-1", program=1, runs_planned=1), start=True
    )
    assert stored.refusal is Refusal.INVALID_REQUEST, stored
    assert stored.field_name == "actor.service"
    assert "granted to gateways.mes" in stored.detail and "'web'" in stored.detail
    assert await orders.get("FORGED-1") is None
    acted = await alarms.act(
        "safety.estop", AlarmAction.ACK, forged, frozenset(), "", 0, op1_at_console.session
    )
    assert not acted.done and acted.refusal is ActionRefusal.FORGED

    jobs_side = await _ledgered(launcher, FORGED_ACTION, "jobs")
    alarms_side = await _ledgered(launcher, FORGED_ACTION, "alarms")
    for record, capability in ((jobs_side[0], "jobOrders"), (alarms_side[0], "alarmActions")):
        assert record.result == "refused"
        assert record.person == "op1"
        assert record.parameters["capability"] == capability
        assert record.parameters["claimed_service"] == "web"
        assert record.parameters["real_service"] == "gateways.mes"
    assert not search(ledger_paths(launcher._settings.state_dir).db, action_prefix="job.store")


async def test_a_forged_stop_still_stops_but_under_the_mes_gateways_name(
    launcher: Launcher,
) -> None:
    stop = StopClient(await _mes_cap(launcher, "stop"))
    result = await stop.stop(FORGED, "forged stop (test)")
    assert result.ledger_seq > 0  # a stop is never refused: stopping is always safe
    [record] = await _ledgered(launcher, FORGED_ACTION, "gateways.plc")
    assert record.result == "carried out as gateways.mes"
    assert record.parameters["claimed_service"] == "web"


async def test_a_person_comes_from_an_identity_session_never_from_a_name(
    launcher: Launcher,
) -> None:
    orders = JobOrdersClient(await _mes_cap(launcher, "jobOrders"))
    job = JobOrder(job_order_id="NAMED-1", program=1, runs_planned=1)
    # The right service, but only a name: refused, and ledgered by jobs.
    named = await orders.submit(Actor("gateways.mes", "op1", "opcua:x"), job, start=True)
    assert named.field_name == "actor.session" and "no identity session" in named.detail
    bogus = Actor("gateways.mes", "mes", "opcua:x", session="x509-not-a-session")
    unknown = await orders.submit(bogus, job, start=False)
    assert unknown.field_name == "actor.session" and "not valid" in unknown.detail
    # The MES account's real session (as the gateway opens it at ActivateSession): a claim to
    # be op1 with it is refused; with no name or service at all the session names the person.
    mes = await logged_in(launcher, "mes", "mes-sim", holder="gateways.mes", terminal="opcua:x")
    claimed = await orders.submit(Actor("gateways.mes", "op1", "opcua:x", mes.session), job, True)
    assert claimed.field_name == "actor.session" and "'mes'" in claimed.detail
    assert await orders.get("NAMED-1") is None
    unresolved = await _ledgered(launcher, "actor.unresolved", "jobs", count=3)
    assert [r.parameters["claimed_person"] for r in unresolved] == ["op1", "mes", "op1"]

    stored = await orders.submit(Actor("", "", "opcua:x", session=mes.session), job, start=False)
    assert stored.ok, stored
    status = await orders.get("NAMED-1")
    assert status is not None
    assert (status.history[0].actor.service, status.history[0].actor.person) == (
        "gateways.mes",
        "mes",
    )
    [entry] = await _ledgered(launcher, "job.store", "jobs")
    assert (entry.person, entry.parameters["via"]) == ("mes", "gateways.mes")


async def test_a_job_stored_over_opc_ua_names_the_mes_gateway_and_the_mes_account(
    running_cell: RunningCell,
) -> None:
    wait_for(lambda: running_cell.status()["safety"]["ok"], 15, what="safe")
    async with connect(running_cell) as mes:
        stored = await mes.store(job_order("MES-ID-1", program="2", runs=1), start=True)
        assert stored.StatusCode.is_good() and return_status(stored) == RS_OK
        operator = running_cell.client("op1", "op1-sim")

        async def pending() -> Any:
            listed = operator.get("/api/approvals?state=pending").json()
            return next((a for a in listed if a["job_id"] == "MES-ID-1"), None)

        approval = await eventually(pending, 10, "the approval request")
    assert (approval["requested_by"], approval["requested_via"]) == ("mes", "mes")
    job = running_cell.client().get("/api/jobs/MES-ID-1").json()
    assert job["history"][0]["by"] == {"service": "gateways.mes", "person": "mes"}
    stores = [r for r in ledger(running_cell) if r.action == "job.store_and_start"]
    assert [(r.source, r.person, r.parameters["via"]) for r in stores] == [
        ("jobs", "mes", "gateways.mes")
    ]
    assert not [r for r in ledger(running_cell) if r.action in {FORGED_ACTION, "actor.unresolved"}]
