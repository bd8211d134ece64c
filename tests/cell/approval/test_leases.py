"""Cycle leases: one run, the approved cycles only, and death on every reason the design names."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from cell import (
    ApprovalState,
    CellMode,
    CellStatus,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    CommandResult,
    RemoteFailure,
    RobotMode,
    SafetyReason,
    Signature,
)
from cell.approval import (
    ApprovalService,
    ApprovalStore,
    CycleLease,
    IdentityService,
    IdentityStore,
    LoginLimits,
    ProgramTiming,
)
from tests.cell.approval.conftest import (
    Cell,
    approve,
    open_approvals,
    ready_status,
    run_request,
    safe_snapshot,
    settle,
)


async def _lease(approvals: ApprovalService, runs: int = 3, program: int = 2) -> CycleLease:
    """Ask as op1, approve as op2, and take the lease as the jobs service would."""
    outcome = await approvals.ask(run_request(runs=runs, program=program))
    assert outcome.accepted, outcome.reason
    decision = await approvals.sign(outcome.approval_id, approve("op2"))
    assert decision.accepted, decision.reason
    offer = await approvals.wait_for_lease(outcome.approval_id)
    assert offer.granted and isinstance(offer.lease, CycleLease)
    return offer.lease


async def _state(approvals: ApprovalService, lease: CycleLease) -> ApprovalState:
    record = await approvals.get(lease.approval_id)
    assert record is not None
    return record.state


async def _live(cell: Cell, lease: CycleLease, seconds: int) -> None:
    """Time passes with the holder sending a keep-alive every second."""
    for _ in range(seconds):
        await lease.keep_alive()
        await cell.clock.advance(1)


async def test_run_selects_the_program_then_starts_it_with_fresh_frames(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    result = await lease.run()
    assert result.accepted
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START]
    (_, select, program), (_, start, _) = cell.port.calls
    assert program == 2
    assert 0 < select.seq < start.seq
    for frame in (select, start):
        assert frame.source.service == "cell.approval"
        assert (frame.source.person, frame.source.terminal) == ("op2", "console-2")
        assert frame.approval_id == lease.approval_id
        assert frame.mode is CellMode.AUTO
        assert frame.safety_revision == cell.safety.latest.revision
        assert frame.deadline_ns - frame.issued_ns == 2 * 10**9
        assert frame.issued_ns == cell.clock.monotonic_ns()
    assert await _state(approvals, lease) is ApprovalState.EXECUTING
    entry = cell.ledger.last("approval.lease_run")
    assert entry.person == "op2" and entry.result == "accepted"
    assert entry.parameters["select_outcome"] == entry.parameters["start_outcome"] == "accepted"
    state = await lease.state()
    assert state.alive and state.started and state.reason == "running"


async def test_the_approval_is_executing_on_disk_before_the_first_command(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    seen: list[ApprovalState] = []
    execute = cell.port.execute

    async def watching(kind: CommandKind, frame: CommandFrame, program: int | None = None):  # type: ignore[no-untyped-def]
        # A second connection reads the database file, as a restarted process would.
        from cell.approval import ApprovalStore

        other = ApprovalStore(cell.tmp_path / "approvals.sqlite3")
        record = other.get(lease.approval_id)
        other.close()
        assert record is not None
        seen.append(record.state)
        return await execute(kind, frame, program)

    cell.port.execute = watching  # type: ignore[method-assign]
    assert (await lease.run()).accepted
    assert seen == [ApprovalState.EXECUTING, ApprovalState.EXECUTING]


async def test_a_lease_runs_at_most_once(approvals: ApprovalService, cell: Cell) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    again = await lease.run()
    assert again.outcome is CommandOutcome.REJECTED_REPLAYED
    assert "already run" in again.detail
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START]


async def test_the_service_stops_the_cycle_at_the_approved_count(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals, runs=3)
    assert (await lease.run()).accepted
    for done in (1, 2):
        await cell.cycles(done)
        assert (await lease.state()).cycles_done == done and lease.alive
    await cell.cycles(3)
    state = await lease.state()
    assert not state.alive and state.cycles_done == 3
    assert state.reason == "cycle limit reached (3 cycles)"
    assert cell.port.kinds[-1] is CommandKind.STOP
    assert await _state(approvals, lease) is ApprovalState.EXECUTED
    died = cell.ledger.last("approval.lease_died")
    assert died.result == "cycle_limit" and died.parameters["stop_outcome"] == "accepted"
    assert cell.ledger.last("approval.executed").parameters["reason"] == (
        "cycle limit reached (3 cycles) after 3 of 3 cycles"
    )
    assert not await lease.keep_alive()
    assert (await lease.resume()).outcome is CommandOutcome.REJECTED_NOT_READY


async def test_cycles_are_counted_from_the_start_even_if_the_counter_was_high(
    approvals: ApprovalService, cell: Cell
) -> None:
    await cell.cycles(41)  # the last run left the counter at 41; the PLC resets it at START
    lease = await _lease(approvals, runs=2)
    assert (await lease.run()).accepted
    await cell.cycles(1)
    assert lease.alive and (await lease.state()).cycles_done == 1
    await cell.cycles(2)
    assert not lease.alive


async def test_a_safety_trip_kills_the_lease_and_sends_nothing_when_the_plc_aborted(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    sent = len(cell.port.calls)
    await cell.trip()
    await cell.clock.advance(2)
    state = await lease.state()
    assert not state.alive and state.reason == "safety trip (estop, safety_reset_required)"
    assert len(cell.port.calls) == sent, "no command after the trip: the PLC aborted the program"
    for refused in (await lease.run(), await lease.resume(), await lease.hold()):
        assert not refused.accepted
    assert (await lease.resume()).outcome is CommandOutcome.REJECTED_UNSAFE
    assert len(cell.port.calls) == sent
    assert await _state(approvals, lease) is ApprovalState.EXECUTED
    assert cell.ledger.last("approval.lease_died").parameters["stop_outcome"] == "not_sent"


async def test_after_a_trip_a_robot_that_still_runs_is_stopped(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    # Safety reads as lost (say the image is stale) while the PLC still reports running.
    await cell.safety.publish(dataclasses.replace(safe_snapshot(9), ok=False, link_up=False))
    await settle()
    assert not lease.alive
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START]  # grace first
    await cell.clock.advance(1.1)
    await settle()
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START, CommandKind.STOP]


async def test_a_mode_change_kills_the_lease_and_stops_a_cycle_the_plc_left_running(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    await cell.safety.publish(safe_snapshot(7, mode=CellMode.T1))
    await settle()
    state = await lease.state()
    assert not state.alive and state.reason == "mode changed (auto to t1)"
    # The PLC aborts the program on a mode change by itself; it gets a moment to show that.
    await cell.clock.advance(1.1)
    await settle()
    assert cell.port.kinds[-1] is CommandKind.STOP
    died = cell.ledger.last("approval.lease_died")
    assert died.parameters["stop_when"] == "the robot still moved 1 s later"
    assert (await lease.run()).outcome is CommandOutcome.REJECTED_REPLAYED


async def test_a_mode_change_before_the_run_voids_the_approval(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    await cell.safety.publish(safe_snapshot(7, mode=CellMode.T2))
    await settle()
    refused = await lease.run()
    assert refused.outcome is CommandOutcome.REJECTED_WRONG_MODE
    assert cell.port.calls == []
    record = await approvals.get(lease.approval_id)
    assert record is not None and record.state is ApprovalState.FAILED
    assert record.reason == "mode changed (auto to t2)"


async def test_a_lease_lives_from_its_program_cycle_time_and_expires(
    cell: Cell, identity: IdentityService
) -> None:
    # Lifetime 3 runs x 20 s x 1.5 + 60 s = 150 s, whatever the approval's own expiry.
    timings = {2: ProgramTiming(cycle_s=20.0)}
    async with open_approvals(cell, identity, expiry_s=30.0, timings=timings) as approvals:
        lease = await _lease(approvals, runs=3)
        assert (await lease.run()).accepted
        await _live(cell, lease, 149)
        assert lease.alive
        await _live(cell, lease, 1)
        state = await lease.state()
        assert not state.alive and state.reason == "expired"
        assert cell.port.kinds[-1] is CommandKind.STOP
        assert cell.ledger.last("approval.lease_died").parameters["stop_when"] == "at once"
        assert (await lease.hold()).outcome is CommandOutcome.REJECTED_LATE


async def test_time_held_does_not_count_against_the_lease(
    cell: Cell, identity: IdentityService
) -> None:
    # 30 s cycles, 3 runs: 195 s of lifetime; a 60 s hold in the middle must not cost any of it.
    timings = {2: ProgramTiming(cycle_s=30.0)}
    async with open_approvals(cell, identity, timings=timings) as approvals:
        lease = await _lease(approvals, runs=3)
        assert (await lease.run()).accepted
        await _live(cell, lease, 100)
        expires_before = (await lease.state()).expires_at_ns
        assert (await lease.hold()).accepted and lease.held
        await _live(cell, lease, 60)
        assert (await lease.state()).expires_at_ns == expires_before + 60 * 10**9
        assert (await lease.resume()).accepted and not lease.held
        await _live(cell, lease, 94)
        assert lease.alive, "the minute held was not counted"
        await _live(cell, lease, 1)
        assert not lease.alive and (await lease.state()).reason == "expired"


async def test_a_lease_expiring_mid_cycle_lets_the_cycle_finish_when_the_program_allows(
    cell: Cell, identity: IdentityService
) -> None:
    timings = {2: ProgramTiming(cycle_s=10.0, stop_at_cycle_end=True)}
    async with open_approvals(cell, identity, timings=timings) as approvals:
        lease = await _lease(approvals, runs=2)  # 2 x 10 x 1.5 + 60 = 90 s
        assert (await lease.run()).accepted
        await cell.cycles(1)
        await _live(cell, lease, 90)
        assert not lease.alive and (await lease.state()).reason == "expired"
        assert cell.port.kinds[-1] is CommandKind.START, "the cycle under way is not cut"
        await cell.clock.advance(5)
        await cell.cycles(2)  # the cycle ends
        await cell.clock.advance(0.1)
        await settle()
        assert cell.port.kinds[-1] is CommandKind.STOP
        died = cell.ledger.last("approval.lease_died")
        assert died.parameters["stop_when"].startswith("at the end of its cycle")


async def test_a_lease_that_dies_on_untrusted_data_stops_at_once(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    # A corrupt image: the gateway cannot tell what the robot does; unknown is not stopped.
    corrupt = dataclasses.replace(safe_snapshot(9), ok=False, reasons=(SafetyReason.IMAGE_CORRUPT,))
    await cell.safety.publish(corrupt)
    latest = cell.status.latest
    await cell.status.publish(
        dataclasses.replace(
            CellStatus.unknown(), revision=latest.revision + 1, link_up=True, known=False
        )
    )
    await settle()
    assert not lease.alive
    assert cell.port.kinds[-1] is CommandKind.STOP  # no grace: nothing proves it stopped
    died = cell.ledger.last("approval.lease_died")
    assert died.parameters["stop_when"] == "at once: the PLC's state cannot be trusted"


async def test_a_holder_that_stops_sending_keep_alives_loses_the_lease_and_the_cycle_stops(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    await _live(cell, lease, 10)
    assert await lease.keep_alive()
    await cell.clock.advance(2.9)
    assert lease.alive
    await cell.clock.advance(0.1)
    await settle()
    state = await lease.state()
    assert not state.alive and state.reason == "no keep-alive for 3 s"
    assert cell.port.kinds[-1] is CommandKind.STOP
    stop = cell.port.calls[-1][1]
    assert stop.seq > cell.port.calls[-2][1].seq and stop.approval_id == lease.approval_id
    assert await _state(approvals, lease) is ApprovalState.EXECUTED


async def test_an_unused_lease_without_keep_alive_dies_and_fails_its_approval(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    await cell.clock.advance(3)
    await settle()
    assert not lease.alive
    assert cell.port.calls == []
    record = await approvals.get(lease.approval_id)
    assert record is not None and record.state is ApprovalState.FAILED
    assert record.reason == "no keep-alive for 3 s"


async def test_revocation_needs_a_supervisor_or_the_approver_and_stops_the_cycle(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    done, reason = await approvals.revoke_lease(
        lease.lease_id, Signature("op1", "op1-sim", "revoke")
    )
    assert not done and "a supervisor, an admin or its approver may" in reason
    done, reason = await approvals.revoke_lease(
        lease.lease_id, Signature("sup1", "wrong", "revoke")
    )
    assert not done and reason == "wrong user name or password"
    assert lease.alive
    assert cell.ledger.actions("approval.lease_revoke") == [
        "approval.lease_revoke_refused",
        "approval.lease_revoke_refused",
    ]
    done, reason = await approvals.revoke_lease(
        lease.lease_id, Signature("sup1", "sup1-sim", "revoke", "gripper slipping")
    )
    assert done and reason.startswith("lease revoked")
    state = await lease.state()
    assert not state.alive and state.reason == "revoked by sup1: gripper slipping"
    assert cell.port.kinds[-1] is CommandKind.STOP
    entry = cell.ledger.last("approval.lease_revoke")
    assert entry.person == "sup1" and entry.parameters["comment"] == "gripper slipping"
    assert await approvals.leases() == []
    done, reason = await approvals.revoke_lease(lease.lease_id, approve("sup1"))
    assert not done and "no lease in force" in reason


async def test_the_approver_may_revoke_their_lease(approvals: ApprovalService) -> None:
    lease = await _lease(approvals)
    done, _ = await approvals.revoke_lease(lease.lease_id, Signature("op2", "op2-sim", "revoke"))
    assert done and not lease.alive
    assert await _state(approvals, lease) is ApprovalState.FAILED


async def test_failed_logins_never_block_a_revocation(
    identity_store: IdentityStore, cell: Cell
) -> None:
    # Five failures lock the source they came from (no delay between them, so no time passes).
    limits = LoginLimits(first_delay_s=0.0)
    identity = IdentityService(identity_store, cell.clock, cell.ledger, limits=limits)
    identity.ensure_sim_users()
    async with open_approvals(cell, identity) as approvals:
        lease = await _lease(approvals)
        assert (await lease.run()).accepted
        for n in range(5):
            await identity.login("sup1", f"guess{n}", "login page")
        for n in range(50):
            await identity.login(f"stranger{n}", "guess", "login page")
        assert not (await identity.login("sup1", "sup1-sim", "login page")).ok
        done, reason = await approvals.revoke_lease(
            lease.lease_id, Signature("sup1", "sup1-sim", "revoke", "login flood", "console-3")
        )
        assert done, reason
        assert not lease.alive and cell.port.kinds[-1] is CommandKind.STOP


async def test_wrong_passwords_at_revoking_lock_revoking_for_that_person_only(
    approvals: ApprovalService, identity: IdentityService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    for n in range(5):
        done, reason = await approvals.revoke_lease(
            lease.lease_id, Signature("sup1", f"guess{n}", "revoke")
        )
        assert not done and reason == "wrong user name or password"
    done, reason = await approvals.revoke_lease(
        lease.lease_id, Signature("sup1", "sup1-sim", "revoke")
    )
    assert not done
    assert reason == (
        "too many wrong passwords at revoking, so revoking is locked for sup1; try again in 30 s"
    )
    assert cell.ledger.last("approval.lease_revoke_refused").parameters["reason"] == reason
    assert lease.alive
    assert (await identity.login("sup1", "sup1-sim", "t")).ok, "logging in is not locked"
    done, reason = await approvals.revoke_lease(
        lease.lease_id, Signature("admin", "admin-sim", "revoke", "sup1 is locked out")
    )
    assert done, reason


async def test_hold_resume_and_finish(approvals: ApprovalService, cell: Cell) -> None:
    lease = await _lease(approvals)
    assert (await lease.hold()).outcome is CommandOutcome.REJECTED_NOT_READY  # nothing runs yet
    assert (await lease.run()).accepted
    assert (await lease.hold()).accepted
    assert (await lease.resume()).accepted
    finished = await lease.finish()
    assert finished.accepted and not lease.alive
    assert cell.port.kinds == [
        CommandKind.SELECT_PROGRAM,
        CommandKind.START,
        CommandKind.HOLD,
        CommandKind.RESUME,
        CommandKind.STOP,
    ]
    assert cell.ledger.actions("approval.lease_") == [
        "approval.lease_run",
        "approval.lease_hold",
        "approval.lease_resume",
        "approval.lease_died",
        "approval.lease_finish",
    ]
    # Finishing again sends nothing: the robot is stopped.
    again = await lease.finish()
    assert again.accepted and "already ended" in again.detail
    assert len(cell.port.calls) == 5
    assert await _state(approvals, lease) is ApprovalState.EXECUTED


async def test_a_robot_fault_kills_the_lease(approvals: ApprovalService, cell: Cell) -> None:
    lease = await _lease(approvals)
    assert (await lease.run()).accepted
    latest = cell.status.latest
    await cell.status.publish(
        dataclasses.replace(
            latest,
            revision=latest.revision + 1,
            faulted=True,
            robot_fault_code=31,
            robot_mode=RobotMode.FAULT,
            program_running=False,
        )
    )
    await settle()
    assert not lease.alive and (await lease.state()).reason == "robot fault (code 31)"


async def test_a_refused_selection_fails_the_approval_and_sends_nothing_more(
    approvals: ApprovalService, cell: Cell
) -> None:
    cell.port.answers[CommandKind.SELECT_PROGRAM] = CommandResult(
        CommandOutcome.REFUSED_BY_PLC, "The PLC refused select_program: not allowed."
    )
    lease = await _lease(approvals)
    result = await lease.run()
    assert result.outcome is CommandOutcome.REFUSED_BY_PLC
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM]
    record = await approvals.get(lease.approval_id)
    assert record is not None and record.state is ApprovalState.FAILED
    assert "not allowed" in record.reason
    assert not lease.alive and (await lease.run()).outcome is CommandOutcome.REJECTED_REPLAYED


async def test_a_gateway_that_dies_during_start_fails_the_approval_and_is_sent_a_stop(
    approvals: ApprovalService, cell: Cell
) -> None:
    cell.port.raises[CommandKind.START] = RemoteFailure("disconnected: gateway gone")
    lease = await _lease(approvals)
    result = await lease.run()
    assert result.outcome is CommandOutcome.LINK_DOWN
    assert "could not be reached" in result.detail
    # START may have reached the PLC before the gateway died: the lease stops to be sure.
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START, CommandKind.STOP]
    assert await _state(approvals, lease) is ApprovalState.FAILED


async def test_a_lease_whose_approval_was_settled_elsewhere_refuses_to_run(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    # As if another process had settled it (the database is the authority, not this object).
    other = ApprovalStore(cell.tmp_path / "approvals.sqlite3")
    assert other.transition(
        lease.approval_id, [ApprovalState.APPROVED], ApprovalState.FAILED, reason="test"
    )
    other.close()
    refused = await lease.run()
    assert refused.outcome is CommandOutcome.INVALID
    assert refused.detail == "Not run: the approval is failed, not approved; nothing was sent."
    assert cell.port.calls == [] and not lease.alive
    assert (await asyncio.wait_for(lease.finish(), 1)).accepted


async def test_run_waits_for_a_ready_cell_without_spending_the_lease(
    approvals: ApprovalService, cell: Cell
) -> None:
    lease = await _lease(approvals)
    await cell.status.publish(dataclasses.replace(cell.status.latest, cmd_enabled=False))
    refused = await lease.run()
    assert refused.outcome is CommandOutcome.REJECTED_NOT_READY and "CMD_ENABLED" in refused.detail
    assert lease.alive and cell.port.calls == []
    await cell.status.publish(dataclasses.replace(cell.status.latest, cmd_enabled=True))
    assert (await lease.run()).accepted


async def test_stopping_the_service_stops_a_running_cycle(
    cell: Cell, identity: IdentityService
) -> None:
    async with open_approvals(cell, identity) as approvals:
        lease = await _lease(approvals)
        assert (await lease.run()).accepted
    assert cell.port.kinds[-1] is CommandKind.STOP
    assert (await lease.state()).reason == "the approval service stopped"


@pytest.mark.parametrize("restarts", [1, 2])
async def test_frame_seqs_keep_rising_across_restarts(
    cell: Cell, identity: IdentityService, restarts: int
) -> None:
    for _ in range(restarts + 1):
        async with open_approvals(cell, identity) as approvals:
            lease = await _lease(approvals)
            assert (await lease.run()).accepted
            await lease.finish()
    seqs = [frame.seq for _, frame, _ in cell.port.calls]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


async def test_unknown_readings_and_a_wrap_count_right(
    approvals: ApprovalService, cell: Cell
) -> None:
    latest = cell.status.latest
    await cell.status.publish(dataclasses.replace(latest, cycle_count=65534))
    lease = await _lease(approvals, runs=5)
    assert (await lease.run()).accepted  # START: the PLC resets the counter to 0
    await cell.cycles(2)
    # The gateway restarts: an unknown reading (zeros) is neither a reset nor a count.
    unknown = dataclasses.replace(CellStatus.unknown(), revision=cell.status.latest.revision + 1)
    await cell.status.publish(unknown)
    await settle()
    assert lease.alive, "an unknown reading is not the robot stopping"
    known = dataclasses.replace(
        ready_status(robot_mode=RobotMode.RUNNING, program_running=True, cycle_count=3),
        revision=unknown.revision + 1,
        read_at_mono_ns=cell.clock.monotonic_ns(),
    )
    await cell.status.publish(known)
    await settle()
    assert (await lease.state()).cycles_done == 3
