"""How a job, its history and its counter mark are written as rows of the job store, and read.

Each column list goes with the function that gives its values in the same order; `jobs._store`
builds its statements from them.
"""

from __future__ import annotations

import json
import sqlite3

from cell import Actor
from cell._jobtypes import (
    JobOrder,
    JobParameter,
    JobResult,
    JobState,
    JobSubstate,
    StateChange,
)
from jobs._counting import CounterMark, RunCounters
from jobs._model import InterruptCause, JobRecord

JOB_COLUMNS = (
    "job_order_id, program, runs_planned, priority, start_time_ns, end_time_ns, name, "
    "parameters_json, state, substate, runs_completed, parts_good, parts_bad, result, "
    "started_at_ns, ended_at_ns, approval_id, stored_at_ns, started_by_json, resume_by_json, "
    "interrupt_cause, removed_at_ns"
)
JOB_PLACEHOLDERS = ", ".join("?" for _ in JOB_COLUMNS.split(","))
INSERT_CHANGE = (
    "INSERT INTO job_history (job_seq, at_ns, state, substate, reason, actor_service, "
    "actor_person, actor_terminal) VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
)
JOB_ASSIGNMENTS = ", ".join(f"{c.strip()} = ?" for c in JOB_COLUMNS.split(","))
UPSERT_MARK = (
    "INSERT OR REPLACE INTO job_counter_mark (job_seq, run_id, started, cycle_count, "
    "parts_good, parts_bad) VALUES (?, ?, ?, ?, ?, ?)"
)


def _actor_json(actor: Actor | None) -> str:
    if actor is None:
        return ""
    values = {"service": actor.service, "person": actor.person, "terminal": actor.terminal}
    return json.dumps(values)


def _actor_from_json(text: str) -> Actor | None:
    if not text:
        return None
    values = json.loads(text)
    return Actor(
        service=str(values["service"]),
        person=str(values.get("person", "")),
        terminal=str(values.get("terminal", "")),
    )


def job_values(record: JobRecord) -> tuple[object, ...]:
    """The job's row values, in the order of JOB_COLUMNS."""
    order = record.order
    parameters = [{"key": p.key, "value": p.value, "unit": p.unit} for p in order.parameters]
    return (
        order.job_order_id,
        order.program,
        order.runs_planned,
        order.priority,
        order.start_time_ns,
        order.end_time_ns,
        order.name,
        json.dumps(parameters),
        record.state.value,
        record.substate.value,
        record.runs_completed,
        record.parts_good,
        record.parts_bad,
        record.result.value,
        record.started_at_ns,
        record.ended_at_ns,
        record.approval_id,
        record.stored_at_ns,
        _actor_json(record.started_by),
        _actor_json(record.resume_by),
        record.cause.value,
        record.removed_at_ns,
    )


def change_values(job_seq: int, change: StateChange) -> tuple[object, ...]:
    """A history row's values, in the order of INSERT_CHANGE."""
    return (
        job_seq,
        change.at_ns,
        change.state.value,
        change.substate.value,
        change.reason,
        change.actor.service,
        change.actor.person,
        change.actor.terminal,
    )


def record_from_row(row: sqlite3.Row, history: tuple[StateChange, ...]) -> JobRecord:
    """The job a job row holds, with its history read separately."""
    order = JobOrder(
        job_order_id=row["job_order_id"],
        program=row["program"],
        runs_planned=row["runs_planned"],
        priority=row["priority"],
        start_time_ns=row["start_time_ns"],
        end_time_ns=row["end_time_ns"],
        name=row["name"],
        parameters=tuple(
            JobParameter(key=p["key"], value=p["value"], unit=p.get("unit", ""))
            for p in json.loads(row["parameters_json"])
        ),
    )
    return JobRecord(
        seq=row["seq"],
        order=order,
        state=JobState(row["state"]),
        substate=JobSubstate(row["substate"]),
        stored_at_ns=row["stored_at_ns"],
        runs_completed=row["runs_completed"],
        parts_good=row["parts_good"],
        parts_bad=row["parts_bad"],
        result=JobResult(row["result"]),
        started_at_ns=row["started_at_ns"],
        ended_at_ns=row["ended_at_ns"],
        approval_id=row["approval_id"],
        started_by=_actor_from_json(row["started_by_json"]),
        resume_by=_actor_from_json(row["resume_by_json"]),
        cause=InterruptCause(row["interrupt_cause"]),
        removed_at_ns=row["removed_at_ns"],
        history=history,
    )


def change_from_row(row: sqlite3.Row) -> StateChange:
    """The history entry a history row holds."""
    return StateChange(
        at_ns=row["at_ns"],
        state=JobState(row["state"]),
        substate=JobSubstate(row["substate"]),
        reason=row["reason"],
        actor=Actor(
            service=row["actor_service"],
            person=row["actor_person"],
            terminal=row["actor_terminal"],
        ),
    )


def mark_values(job_seq: int, mark: CounterMark) -> tuple[object, ...]:
    """A counter mark row's values, in the order of UPSERT_MARK."""
    counters = mark.counters
    return (
        job_seq,
        mark.run_id,
        int(mark.started),
        None if counters is None else counters.cycles,
        None if counters is None else counters.good,
        None if counters is None else counters.bad,
    )


def mark_from_row(row: sqlite3.Row) -> CounterMark:
    """The counter mark a counter mark row holds."""
    counters = None
    if row["cycle_count"] is not None:
        counters = RunCounters(row["cycle_count"], row["parts_good"], row["parts_bad"])
    return CounterMark(run_id=row["run_id"], started=bool(row["started"]), counters=counters)
