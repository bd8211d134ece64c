"""The authority table: the core rule of DESIGN §1 holds in the table the launcher obeys."""

from __future__ import annotations

from pathlib import Path

from cell import schema
from cell._authority import (
    AUTHORITY,
    INTERPRETING_SERVICES,
    JOBS,
    LAUNCHER,
    LAUNCHER_SERVES,
    MES,
    MINTED,
    PHYSICAL_CAPABILITIES,
    PLC,
    WEB,
    relayed_by,
    render_markdown,
    served_as,
    service,
    splice_into,
    start_order,
)

ROOT = Path(__file__).resolve().parents[2]


def test_no_interpreting_service_holds_physical_authority() -> None:
    for spec in AUTHORITY:
        if spec.name in INTERPRETING_SERVICES:
            held = {g.capability for g in spec.holds}
            assert not held & PHYSICAL_CAPABILITIES, (
                f"{spec.name} holds {held & PHYSICAL_CAPABILITIES}"
            )


def test_only_the_approval_service_holds_cell_command() -> None:
    holders = {s.name for s in AUTHORITY for g in s.holds if g.capability == "cellCommand"}
    assert holders == {"cell.approval"}


def test_only_the_plc_gateway_serves_safety_state_and_nothing_sets_it() -> None:
    servers = {s.name for s in AUTHORITY if "safetyState" in s.serves}
    assert servers == {PLC}
    methods = set(schema.safety.SafetyState.schema.method_names)
    assert methods == {"current", "subscribe"}


def test_every_grant_names_a_service_that_serves_it() -> None:
    served = {(s.name, c) for s in AUTHORITY for c in s.serves}
    served |= {(LAUNCHER, c) for c in LAUNCHER_SERVES}
    for spec in AUTHORITY:
        for grant in spec.holds:
            assert (grant.issuer, served_as(grant.capability)) in served, f"{spec.name}: {grant}"


def test_actor_caps_are_minted_per_holder_and_only_the_launcher_holds_minters() -> None:
    # Who relays a call comes from the grant (DESIGN §2): each holder gets its own bound cap.
    takes_actor = {"jobOrders", "approvalRequests", "approvalDesk", "alarmActions", "stop"}
    assert takes_actor | {"auditWriter"} == set(MINTED)
    held = {g.capability for s in AUTHORITY for g in s.holds}
    served = {c for s in AUTHORITY for c in s.serves}
    for capability, minter in MINTED.items():
        assert minter in served and capability not in served, capability
        assert minter not in held, f"only the launcher may hold {minter}"


def test_jobs_reaches_identity_and_only_the_mes_gateway_vouches_for_certificate_users() -> None:
    holders = {s.name for s in AUTHORITY for g in s.holds if g.capability == "certificateSessions"}
    assert holders == {MES}
    assert "identity" in {g.capability for g in service(JOBS).holds}
    assert relayed_by(JOBS) == {WEB, MES}


def test_every_capability_name_is_a_field_of_the_host_bundle() -> None:
    fields = set(schema.host.Capabilities.schema.fieldnames)
    for spec in AUTHORITY:
        assert {g.capability for g in spec.holds} <= fields
        assert set(spec.serves) <= fields
    assert set(LAUNCHER_SERVES) <= fields


def test_the_drill_bench_goes_to_the_console_alone_and_only_in_sim() -> None:
    # The runner injects faults and kills services: the launcher runs it, the web may only ask.
    grants = [(s.name, g) for s in AUTHORITY for g in s.holds if g.capability == "drillBench"]
    assert [(name, g.issuer, g.sim_only) for name, g in grants] == [(WEB, LAUNCHER, True)]
    assert not grants[0][1].in_force(sim=False) and grants[0][1].in_force(sim=True)


def test_start_order_puts_issuers_first() -> None:
    started: set[str] = set()
    for spec in start_order():
        assert spec.depends_on <= started, spec.name
        started.add(spec.name)


def test_architecture_doc_shows_the_table_as_built() -> None:
    document = (ROOT / "docs" / "architecture.md").read_text()
    assert splice_into(document) == document, "run `make docs` to regenerate docs/architecture.md"
    assert render_markdown() in document
