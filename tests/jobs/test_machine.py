"""The state table is ISA-95 Job Control's (OPC 10031-4 §6.2.1), arrow for arrow."""

from __future__ import annotations

import itertools

import pytest

from cell._jobtypes import JobState, JobSubstate, Refusal, Transition, TransitionResult
from jobs import CELL_TABLE, ENTRY, TABLE, Move, plan

NAS = JobState.NOT_ALLOWED_TO_START
AS = JobState.ALLOWED_TO_START
RUN = JobState.RUNNING
INT = JobState.INTERRUPTED
END = JobState.ENDED
ABO = JobState.ABORTED

# The spec's numbered transitions (NodeSet TransitionNumber), written out independently of the
# implementation: (from, method) -> (to, number).
SPEC: dict[tuple[JobState, Transition], tuple[JobState, int]] = {
    (NAS, Transition.UPDATE): (NAS, 1),
    (NAS, Transition.START): (AS, 2),
    (AS, Transition.REVOKE_START): (NAS, 3),
    (AS, Transition.UPDATE): (AS, 4),
    (RUN, Transition.PAUSE): (INT, 6),
    (RUN, Transition.STOP): (END, 7),
    (RUN, Transition.ABORT): (ABO, 8),
    (INT, Transition.ABORT): (ABO, 9),
    (INT, Transition.RESUME): (RUN, 10),
    (INT, Transition.STOP): (END, 11),
    (NAS, Transition.ABORT): (ABO, 12),
    (AS, Transition.ABORT): (ABO, 13),
}
# The dotted removals: Cancel takes a not-started job away, Clear an ended or aborted one.
REMOVALS: set[tuple[JobState, Transition]] = {
    (NAS, Transition.CANCEL),
    (AS, Transition.CANCEL),
    (END, Transition.CLEAR),
    (ABO, Transition.CLEAR),
}
# Transition 5 (AllowedToStart -> Running) has no method: only the cell makes it.
SPEC_ARROWS = {number: (frm, to) for (frm, _), (to, number) in SPEC.items()} | {5: (AS, RUN)}


NUMBERED = sorted(SPEC, key=lambda key: SPEC[key][1])


@pytest.mark.parametrize(("state", "transition"), NUMBERED)
def test_every_numbered_transition_goes_where_the_spec_says(
    state: JobState, transition: Transition
) -> None:
    move = plan("J-1", state, transition)
    assert isinstance(move, Move)
    assert (move.state, move.number) == SPEC[(state, transition)]
    assert not move.removes


@pytest.mark.parametrize(("state", "transition"), sorted(REMOVALS, key=str))
def test_cancel_and_clear_remove_the_job(state: JobState, transition: Transition) -> None:
    move = plan("J-1", state, transition)
    assert isinstance(move, Move)
    assert move.removes
    assert move.number is None


def test_nothing_else_is_allowed() -> None:
    assert set(TABLE) == set(SPEC) | REMOVALS


def test_entry_states() -> None:
    assert ENTRY[Transition.STORE].state is NAS
    assert ENTRY[Transition.STORE_AND_START].state is AS
    assert ENTRY[Transition.STORE_AND_START].substate is JobSubstate.WAITING


def test_start_waits_for_approval_and_pause_holds() -> None:
    start = TABLE[(NAS, Transition.START)]
    assert start.substate is JobSubstate.WAITING
    assert TABLE[(RUN, Transition.PAUSE)].substate is JobSubstate.HELD
    # Update keeps AllowedToStart's substate (Waiting stays Waiting).
    assert TABLE[(AS, Transition.UPDATE)].substate_after(JobSubstate.WAITING) is JobSubstate.WAITING


REFUSED = [
    (state, transition)
    for state, transition in itertools.product(JobState, Transition)
    if (state, transition) not in TABLE and transition not in ENTRY
]


@pytest.mark.parametrize(("state", "transition"), REFUSED)
def test_every_other_transition_is_refused_naming_the_state(
    state: JobState, transition: Transition
) -> None:
    refusal = plan("J-7", state, transition)
    assert isinstance(refusal, TransitionResult)
    assert refusal.refusal is Refusal.INVALID_STATE
    assert f"is {state.value}" in refusal.detail
    assert "'J-7'" in refusal.detail


def test_store_of_an_existing_id_is_not_a_transition() -> None:
    refusal = plan("J-1", RUN, Transition.STORE)
    assert isinstance(refusal, TransitionResult)
    assert refusal.field_name == "job_order_id"


def test_the_cells_own_moves_follow_the_spec_arrows() -> None:
    for (state, cell_move), move in CELL_TABLE.items():
        if move.number is None:
            assert move.state is state, f"{cell_move} changes only the substate"
        else:
            assert SPEC_ARROWS[move.number] == (state, move.state), cell_move
    # AllowedToStart has no arrow to Interrupted: nothing the cell does can make one.
    assert not [m for (s, _), m in CELL_TABLE.items() if s is AS and m.state is INT]


def test_state_numbers_are_the_spec_state_numbers() -> None:
    assert [s.number for s in (NAS, AS, RUN, INT, END, ABO)] == [1, 2, 3, 4, 5, 6]


def test_refusal_return_status_bits_follow_isa95_v2_annex_b2() -> None:
    # OPC 10031-4 v2 Annex B.2, Table 95: v2 dropped v1's bit 2 ("Invalid Job Order Command").
    assert Refusal.NONE.return_status == 1
    assert Refusal.UNKNOWN_JOB_ORDER_ID.return_status == 1 << 1
    assert Refusal.INVALID_STATE.return_status == 1 << 3
    assert Refusal.UNABLE_TO_ACCEPT.return_status == 1 << 4
    assert Refusal.INVALID_REQUEST.return_status == 1 << 32
