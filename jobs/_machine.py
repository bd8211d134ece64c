"""The ISA-95 job order state machine (OPC 10031-4 §6.2.1, transition numbers from the NodeSet).

A pure table: which transition is allowed in which state, and where it leads. The methods of
JobOrderControl are `Transition`s; the cell's own moves (it starts an approved job, a safety
trip suspends it, the last run ends it) are `CellMove`s and lead only along the spec's arrows.
Entry (Store, StoreAndStart) and removal (Cancel, Clear) are the spec's dotted pseudo-transitions
and carry no number.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

from cell._jobtypes import JobState, JobSubstate, Refusal, Transition, TransitionResult

NAS = JobState.NOT_ALLOWED_TO_START
AS = JobState.ALLOWED_TO_START
RUNNING = JobState.RUNNING
INTERRUPTED = JobState.INTERRUPTED
ENDED = JobState.ENDED
ABORTED = JobState.ABORTED

# States in which a job occupies the cell or is queued for it.
ACTIVE_STATES = frozenset({AS, RUNNING, INTERRUPTED})


@dataclass(frozen=True, slots=True)
class Move:
    """Where a transition leads: the new state and substate, and the spec's TransitionNumber."""

    state: JobState
    substate: JobSubstate | None  # None keeps the current substate (Update in AllowedToStart)
    number: int | None  # ISA-95 TransitionNumber; None for entry, removal and substate moves
    removes: bool = False  # takes the job off the JobOrderList (Cancel, Clear)

    def substate_after(self, current: JobSubstate) -> JobSubstate:
        """The substate the job has after this move."""
        return current if self.substate is None else self.substate


class CellMove(enum.Enum):
    """The cell's own moves, made by the sequencer rather than asked for by a caller."""

    APPROVED = "approved"  # AllowedToStart/Waiting -> AllowedToStart/Ready
    REQUEUED = "requeued"  # AllowedToStart/Ready -> AllowedToStart/Waiting (restart, lost grant)
    NOT_STARTED = "not_started"  # AllowedToStart -> NotAllowedToStart: rejected, refused, late
    RUNNING = "running"  # AllowedToStart -> Running, once approved and started
    RESUMED = "resumed"  # Interrupted -> Running, once a resume was approved and started
    SUSPENDED = "suspended"  # Running or Interrupted/Held -> Interrupted/Suspended
    COMPLETED = "completed"  # the last planned run is done: Running or Interrupted -> Ended


_N = JobSubstate.NONE
_WAITING = JobSubstate.WAITING

ENTRY: Mapping[Transition, Move] = {
    Transition.STORE: Move(NAS, _N, None),
    Transition.STORE_AND_START: Move(AS, _WAITING, None),
}

TABLE: Mapping[tuple[JobState, Transition], Move] = {
    (NAS, Transition.UPDATE): Move(NAS, _N, 1),
    (AS, Transition.UPDATE): Move(AS, None, 4),
    (NAS, Transition.START): Move(AS, _WAITING, 2),
    (AS, Transition.REVOKE_START): Move(NAS, _N, 3),
    (RUNNING, Transition.PAUSE): Move(INTERRUPTED, JobSubstate.HELD, 6),
    (INTERRUPTED, Transition.RESUME): Move(RUNNING, _N, 10),
    (RUNNING, Transition.STOP): Move(ENDED, _N, 7),
    (INTERRUPTED, Transition.STOP): Move(ENDED, _N, 11),
    (RUNNING, Transition.ABORT): Move(ABORTED, _N, 8),
    (INTERRUPTED, Transition.ABORT): Move(ABORTED, _N, 9),
    (NAS, Transition.ABORT): Move(ABORTED, _N, 12),
    (AS, Transition.ABORT): Move(ABORTED, _N, 13),
    (NAS, Transition.CANCEL): Move(NAS, None, None, removes=True),
    (AS, Transition.CANCEL): Move(AS, None, None, removes=True),
    (ENDED, Transition.CLEAR): Move(ENDED, None, None, removes=True),
    (ABORTED, Transition.CLEAR): Move(ABORTED, None, None, removes=True),
}

CELL_TABLE: Mapping[tuple[JobState, CellMove], Move] = {
    (AS, CellMove.APPROVED): Move(AS, JobSubstate.READY, None),
    (AS, CellMove.REQUEUED): Move(AS, _WAITING, None),
    (AS, CellMove.NOT_STARTED): Move(NAS, _N, 3),
    (AS, CellMove.RUNNING): Move(RUNNING, _N, 5),
    (INTERRUPTED, CellMove.RESUMED): Move(RUNNING, _N, 10),
    (RUNNING, CellMove.SUSPENDED): Move(INTERRUPTED, JobSubstate.SUSPENDED, 6),
    (INTERRUPTED, CellMove.SUSPENDED): Move(INTERRUPTED, JobSubstate.SUSPENDED, None),
    (RUNNING, CellMove.COMPLETED): Move(ENDED, _N, 7),
    (INTERRUPTED, CellMove.COMPLETED): Move(ENDED, _N, 11),
}


def allowed_in(transition: Transition) -> tuple[JobState, ...]:
    """The states in which `transition` is allowed, in StateNumber order."""
    return tuple(state for state in JobState if (state, transition) in TABLE)


def plan(job_order_id: str, state: JobState, transition: Transition) -> Move | TransitionResult:
    """Where `transition` takes a job in `state`, or the refusal naming the state."""
    if transition in ENTRY:
        return TransitionResult(
            Refusal.INVALID_STATE,
            f"job order {job_order_id!r} already exists (it is {state.value}); "
            f"{transition.value} only takes a new job order",
            "job_order_id",
        )
    move = TABLE.get((state, transition))
    if move is not None:
        return move
    states = ", ".join(s.value for s in allowed_in(transition)) or "no state"
    return TransitionResult(
        Refusal.INVALID_STATE,
        f"job order {job_order_id!r} is {state.value}; {transition.value} is allowed only in "
        f"{states}",
    )


def plan_cell_move(state: JobState, move: CellMove) -> Move | None:
    """Where the cell's own move takes a job in `state`; None when the spec has no such arrow."""
    return CELL_TABLE.get((state, move))
