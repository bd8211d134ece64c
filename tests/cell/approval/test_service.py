"""The approval service as its process wires it from the settings: the configured programs, each
lease living as long as its own program's cycles need (DESIGN §7)."""

from __future__ import annotations

from cell import CommandKind, Settings
from cell.approval import ApprovalService, CycleLease, IdentityService
from cell.approval._service import program_timings
from tests.cell.approval.conftest import Cell, approve, open_approvals, run_request, settle

SIM_PROGRAMS = Settings().programs


def _open_as_the_process_does(cell: Cell, identity: IdentityService) -> ApprovalService:
    # What `cell.approval._service.build` hands the service from `settings.programs`.
    return open_approvals(
        cell,
        identity,
        programs=tuple(spec.number for spec in SIM_PROGRAMS),
        timings=program_timings(SIM_PROGRAMS),
    )


async def _lease(approvals: ApprovalService, program: int, runs: int) -> CycleLease:
    """Ask as op1, approve as op2, and take the lease as the jobs service would."""
    outcome = await approvals.ask(run_request(program=program, runs=runs))
    assert outcome.accepted, outcome.reason
    decision = await approvals.sign(outcome.approval_id, approve("op2"))
    assert decision.accepted, decision.reason
    offer = await approvals.wait_for_lease(outcome.approval_id)
    assert offer.granted and isinstance(offer.lease, CycleLease)
    return offer.lease


async def _live(cell: Cell, lease: CycleLease, seconds: int) -> None:
    """Time passes with the holder sending a keep-alive every second."""
    for _ in range(seconds):
        await lease.keep_alive()
        await cell.clock.advance(1)


async def test_a_lease_of_the_long_weld_lives_three_30_s_cycles_with_margin_and_allowance(
    cell: Cell, identity: IdentityService
) -> None:
    async with _open_as_the_process_does(cell, identity) as approvals:
        minted_ns = cell.clock.wall_ns()
        lease = await _lease(approvals, program=6, runs=3)
        # 3 runs x 30 s x 1.5 + 60 s = 195 s, not the 10 s cycle a lease assumes unconfigured.
        assert (await lease.state()).expires_at_ns == minted_ns + 195 * 10**9
        assert (await lease.run()).accepted
        await _live(cell, lease, 194)
        assert lease.alive
        await _live(cell, lease, 1)
        assert not lease.alive and (await lease.state()).reason == "expired"
        # long-weld stops at the end of its cycle: the seam under way is not cut.
        assert cell.port.kinds[-1] is CommandKind.START
        await cell.cycles(1)
        await cell.clock.advance(0.1)
        await settle()
        assert cell.port.kinds[-1] is CommandKind.STOP


async def test_each_program_gets_its_own_lifetime(cell: Cell, identity: IdentityService) -> None:
    async with _open_as_the_process_does(cell, identity) as approvals:
        minted_ns = cell.clock.wall_ns()
        lease = await _lease(approvals, program=2, runs=3)
        # palletize: 3 x 2 s x 1.5 + 60 s.
        assert (await lease.state()).expires_at_ns == minted_ns + 69 * 10**9


async def test_the_configured_programs_are_the_ones_that_may_be_asked_for(
    cell: Cell, identity: IdentityService
) -> None:
    async with _open_as_the_process_does(cell, identity) as approvals:
        outcome = await approvals.ask(run_request(program=7))
        assert not outcome.accepted
        assert outcome.reason == "program 7 is not one of this cell's programs (1, 2, 3, 4, 5, 6)"
