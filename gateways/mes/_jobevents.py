"""What a job status event says, and which job JobOrderControl's CurrentState shows.

The job feed (gateways/mes/_jobfeed.py) turns each new entry of a job's history into one
ISA95JobOrderStatusEventType. An event reports the state its entry leads to, and a removal
(Cancel, Clear) the state the removal leaves: the job order is gone from the system, OPC
10031-4's EndState (§6.2.1.1, Figure 5), which the state machine does not represent and which has
no StateNumber. Reporting the job's last state instead would tell a client filtering for Ended
events that the job ended twice. Each event carries a Severity by what it reports
(`severity_of`; the table is in docs/mes.md).

JobOrderControl's state machine describes the job orders, not one object (OPC 10031-4 §6.2.1),
so its CurrentState follows a rule, `job_in_focus`. Everything here is pure.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from cell import JobResult, JobState, JobStatus, JobSubstate

# Where Cancel and Clear leave a job order (OPC 10031-4 Figure 5): not a state of the state
# machine, so it has no StateNumber of its own; 0 is none of the six (1..6).
END_STATE = "EndState"
END_STATE_NUMBER = 0

# OPC UA Severity (1..1000) of a status event by what it reports; routine changes are low.
SEVERITY_ROUTINE = 100  # stored, started, approved, running, ended as planned, removed
SEVERITY_HELD = 300  # paused on request: the cell stands until it is resumed
SEVERITY_SUSPENDED = 500  # the cell suspended the job itself (a safety stop, a fault)
SEVERITY_ENDED_SHORT = 500  # ended without the planned result (stopped before its runs)
SEVERITY_ABORTED = 700  # aborted: the job will not be finished
# By state and substate; None stands for any substate of that state.
_SEVERITIES: Mapping[tuple[JobState, JobSubstate | None], int] = {
    (JobState.INTERRUPTED, JobSubstate.HELD): SEVERITY_HELD,
    (JobState.INTERRUPTED, None): SEVERITY_SUSPENDED,
    (JobState.ABORTED, None): SEVERITY_ABORTED,
}


def severity_of(state: JobState, substate: JobSubstate, result: JobResult, removed: bool) -> int:
    """The Severity of an event reporting `state` (or a removal), `result` the job's JobResult."""
    if removed:
        return SEVERITY_ROUTINE
    if state is JobState.ENDED:
        return SEVERITY_ROUTINE if result is JobResult.SUCCESSFUL else SEVERITY_ENDED_SHORT
    exact = _SEVERITIES.get((state, substate))
    return exact if exact is not None else _SEVERITIES.get((state, None), SEVERITY_ROUTINE)


@dataclass(frozen=True, slots=True)
class JobEvent:
    """One ISA95JobOrderStatusEventType: a job's history entry, or its removal."""

    job: JobStatus  # the job as it was when the feed learnt of the entry
    state: JobState  # the entry's state; for a removal, the state the job was removed from
    substate: JobSubstate
    at_ns: int  # when the change happened in the jobs service (wall clock)
    message: str
    removed: bool  # the entry removed the job: the event reports EndState, not `state`
    severity: int  # OPC UA Severity, `severity_of`


def job_in_focus(jobs: Iterable[JobStatus]) -> JobStatus | None:
    """The job JobOrderControl's CurrentState shows: the one the cell is executing (Running or
    Interrupted), else the one changed last; None when the list is empty.

    JobOrderControl's state machine describes job orders, not one object (OPC 10031-4 §6.2.1),
    so its CurrentState needs a rule: the executing job first, so that the next job stored while
    one runs does not make the cell read NotAllowedToStart.
    """
    listed = list(jobs)
    executing = [job for job in listed if job.state in _EXECUTING]
    pool = executing or listed
    if not pool:
        return None
    # The latest change wins; between equal times the job stored later.
    return max(enumerate(pool), key=lambda item: (_last_change_ns(item[1]), item[0]))[1]


_EXECUTING = frozenset({JobState.RUNNING, JobState.INTERRUPTED})


def _last_change_ns(job: JobStatus) -> int:
    return job.history[-1].at_ns if job.history else 0


def entry_event(job: JobStatus, index: int, removing: bool) -> JobEvent:
    """The event of entry `index` of the job's history; `removing` when it removed the job."""
    change = job.history[index]
    job_id = job.order.job_order_id
    reason = f" ({change.reason})" if change.reason else ""
    if removing:
        message = f"{job_id} removed from the job order list{reason}"
    else:
        message = f"{job_id} -> {change.state.value}{reason}"
    severity = severity_of(change.state, change.substate, job.result, removing)
    return JobEvent(job, change.state, change.substate, change.at_ns, message, removing, severity)


def removal_event(job: JobStatus, now_ns: int) -> JobEvent:
    """The removal event of a job found gone by a listing, stamped `now_ns`."""
    message = f"{job.order.job_order_id} removed from the job order list"
    severity = severity_of(job.state, job.substate, job.result, removed=True)
    return JobEvent(job, job.state, job.substate, now_ns, message, True, severity)
