"""Judging an expectation against what was observed: pure functions of a `DrillRecord`.

Each kind of expectation reads one or two channels and says, at a moment `t_ms`, what it sees
(`observe`, a plain dict for the report) and whether that is what the file asked for (`holds`).
`within` passes at the first moment from its cause's start on that holds; `for_ms` fails at the
first moment from its step's start on that does not. `no_command` is judged over a window.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from drills._model import (
    AlarmIs,
    ApprovalIs,
    ConsoleShows,
    Expectation,
    JobIs,
    LedgerHas,
    NoCommand,
    OpcuaEventSeen,
    RobotIs,
    SafetyIs,
)
from drills._observe import DrillRecord
from drills._observe_console import banner_of
from drills._observe_mock import mode_name


@dataclass(frozen=True, slots=True)
class Judge:
    """How one expectation reads the record."""

    expected: dict[str, Any]
    channels: tuple[str, ...]
    observe: Callable[[DrillRecord, float], dict[str, Any]]
    holds: Callable[[dict[str, Any]], bool]
    phrase: Callable[[dict[str, Any]], str]  # what was seen, in words: "safety NOT OK ..."
    # Entries are stamped with when they happened but read a little later: the verdict at a
    # deadline waits this long for them.
    grace_ms: float = 0.0
    window: bool = False  # judged over its whole window (no_command)
    tags: tuple[str, ...] = field(default=())


@dataclass(frozen=True, slots=True)
class Verdict:
    """Passed, failed or not yet decided (`passed` None), at `at_ms`, with what was seen."""

    passed: bool | None
    at_ms: float | None
    observed: dict[str, Any]


def _given(**fields: Any) -> dict[str, Any]:
    return {k: v for k, v in fields.items() if v is not None and v != ()}


def judge_for(what: Expectation, job_id: Callable[[str], str]) -> Judge:
    """The judge of one expectation; `job_id` maps drill-local job ids to the cell's."""
    match what:
        case SafetyIs():
            return _safety(what)
        case ConsoleShows():
            return Judge(
                {"banner": what.banner},
                ("status",),
                lambda r, t: {"banner": banner_of(r.value_at("status", t))},
                lambda o: what.banner.casefold() in o["banner"].casefold(),
                lambda o: f"the banner reads {o['banner']!r}",
            )
        case AlarmIs():
            return _alarm(what)
        case JobIs():
            return _job(what, job_id(what.id))
        case ApprovalIs():
            return _approval(what)
        case NoCommand():
            return _no_command()
        case RobotIs():
            return Judge(
                {"mode": what.mode},
                ("mock",),
                lambda r, t: {"mode": _mode(r.value_at("mock", t))},
                lambda o: o["mode"] == what.mode,
                lambda o: f"robot {o['mode']} at the mock",
            )
        case LedgerHas():
            return _ledger(what)
        case OpcuaEventSeen():
            return _opcua(what, job_id(what.job))
    raise TypeError(f"unknown expectation {what!r}")


def _mode(mock: dict[str, int] | None) -> str | None:
    return None if mock is None else mode_name(mock["ROBOT_MODE"])


def _safety(what: SafetyIs) -> Judge:
    def observe(record: DrillRecord, t: float) -> dict[str, Any]:
        status = record.value_at("status", t)
        if not status:
            return {"ok": None, "reasons": []}
        safety = status.get("safety", {})
        return {"ok": safety.get("ok"), "reasons": list(safety.get("reasons", []))}

    def holds(o: dict[str, Any]) -> bool:
        if o["ok"] is None:
            return False
        return (what.ok is None or o["ok"] == what.ok) and set(what.reasons) <= set(o["reasons"])

    def phrase(o: dict[str, Any]) -> str:
        state = "unknown" if o["ok"] is None else ("OK" if o["ok"] else "NOT OK")
        reasons = f" ({', '.join(o['reasons'])})" if o["reasons"] else ""
        return f"safety {state}{reasons} at the console"

    return Judge(
        _given(ok=what.ok, reasons=list(what.reasons)), ("status",), observe, holds, phrase
    )


def _alarm(what: AlarmIs) -> Judge:
    def observe(record: DrillRecord, t: float) -> dict[str, Any]:
        for alarm in record.value_at("alarms", t) or []:
            if alarm.get("key") == what.key:
                return {
                    "key": what.key,
                    "active": True,
                    "state": alarm.get("state"),
                    "latched": alarm.get("latched"),
                    "first_out": alarm.get("first_out"),
                }
        return {"key": what.key, "active": False}

    def holds(o: dict[str, Any]) -> bool:
        wants_listed = any(v is not None for v in (what.state, what.latched, what.first_out))
        if what.active is not None and o["active"] != what.active:
            return False
        if wants_listed and not o["active"]:
            return False
        return all(
            want is None or o.get(name) == want
            for name, want in (
                ("state", what.state),
                ("latched", what.latched),
                ("first_out", what.first_out),
            )
        )

    def phrase(o: dict[str, Any]) -> str:
        if not o["active"]:
            return f"alarm {what.key} not listed"
        extras = [n for n in ("latched", "first_out") if o.get(n)]
        return f"alarm {what.key} {o['state']}" + (f" ({', '.join(extras)})" if extras else "")

    expected = _given(
        key=what.key,
        active=what.active,
        state=what.state,
        latched=what.latched,
        first_out=what.first_out,
    )
    return Judge(expected, ("alarms",), observe, holds, phrase)


def _job(what: JobIs, cell_id: str) -> Judge:
    def observe(record: DrillRecord, t: float) -> dict[str, Any]:
        job = (record.value_at("jobs", t) or {}).get(cell_id)
        if job is None:
            return {"id": what.id, "state": None, "substate": None}
        return {"id": what.id, "state": job.get("state"), "substate": job.get("substate")}

    def holds(o: dict[str, Any]) -> bool:
        return (what.state is None or o["state"] == what.state) and (
            what.substate is None or o["substate"] == what.substate
        )

    def phrase(o: dict[str, Any]) -> str:
        if o["state"] is None:
            return f"job {what.id} not seen"
        sub = f"/{o['substate']}" if o["substate"] else ""
        return f"job {what.id} {o['state']}{sub}"

    expected = _given(id=what.id, state=what.state, substate=what.substate)
    # Job states are read by id every 0.1 s and stamped with the job history's own times.
    return Judge(expected, ("jobs",), observe, holds, phrase, grace_ms=250)


def _approval(what: ApprovalIs) -> Judge:
    def observe(record: DrillRecord, t: float) -> dict[str, Any]:
        approvals = list((record.value_at("approvals", t) or {}).values())
        if not approvals:
            return {"state": None, "reason": None}
        newest = max(approvals, key=lambda a: str(a.get("requested_at")))
        return {
            "id": newest.get("id"),
            "action": newest.get("action"),
            "state": newest.get("state"),
            "reason": newest.get("reason"),
        }

    def holds(o: dict[str, Any]) -> bool:
        if what.state is not None and o["state"] != what.state:
            return False
        return what.refusal is None or what.refusal.casefold() in str(o["reason"] or "").casefold()

    def phrase(o: dict[str, Any]) -> str:
        if o["state"] is None:
            return "no approval of this drill seen"
        reason = f": {o['reason']}" if o["reason"] else ""
        return f"approval {o['state']}{reason}"

    expected = _given(state=what.state, refusal=what.refusal)
    return Judge(expected, ("approvals",), observe, holds, phrase, tags=("approvals",))


def _no_command() -> Judge:
    # `observe` is asked with the window's start folded into the record's `window_ms`.
    def observe(record: DrillRecord, t: float) -> dict[str, Any]:
        start = record.window_ms
        before = record.value_at("mock", start)
        now = record.value_at("mock", t)
        commands = [
            e
            for e in record.entries_between("journal", start, t)
            if e.get("source") == "supervisor"
        ]
        return {
            "cmd_seq_before": None if before is None else before["CMD_SEQ"],
            "cmd_seq": None if now is None else now["CMD_SEQ"],
            "commands": [
                f"{e.get('command_name') or e.get('command')} {e.get('result')}" for e in commands
            ],
        }

    def holds(o: dict[str, Any]) -> bool:
        return o["cmd_seq"] == o["cmd_seq_before"] and not o["commands"]

    def phrase(o: dict[str, Any]) -> str:
        if holds(o):
            return f"no command reached the PLC (CMD_SEQ {o['cmd_seq']})"
        seen = ", ".join(o["commands"]) or "no journal entry"
        return f"CMD_SEQ {o['cmd_seq_before']} -> {o['cmd_seq']}; the mock executed: {seen}"

    return Judge(
        {"no_command": True}, ("mock", "journal"), observe, holds, phrase, grace_ms=60, window=True
    )


def _ledger(what: LedgerHas) -> Judge:
    def matches(entry: dict[str, Any]) -> bool:
        action = str(entry.get("action", ""))
        ok = action.startswith(what.action) if what.action.endswith(".") else action == what.action
        return ok and (what.outcome is None or what.outcome in str(entry.get("result", "")))

    def observe(record: DrillRecord, t: float) -> dict[str, Any]:
        entries = record.entries_between("ledger", 0.0, t)
        found = next((e for e in entries if matches(e)), None)
        if found is not None:
            return {
                "seq": found.get("seq"),
                "action": found.get("action"),
                "result": found.get("result"),
            }
        return {"entries": len(entries), "actions": sorted({str(e.get("action")) for e in entries})}

    def phrase(o: dict[str, Any]) -> str:
        if "seq" in o:
            return f"ledger #{o['seq']} {o['action']} {o['result']}"
        return f"no such ledger entry among {o['entries']} written since the drill began"

    expected = _given(action=what.action, outcome=what.outcome)
    return Judge(
        expected, ("ledger",), observe, lambda o: "seq" in o, phrase, grace_ms=400, tags=("ledger",)
    )


def _opcua(what: OpcuaEventSeen, cell_id: str) -> Judge:
    def observe(record: DrillRecord, t: float) -> dict[str, Any]:
        events = [e for e in record.entries_between("opcua", 0.0, t) if e.get("job") == cell_id]
        states = [str(e.get("state")) for e in events]
        return {"job": what.job, "states": states}

    def phrase(o: dict[str, Any]) -> str:
        seen = ", ".join(o["states"]) or "none"
        return f"OPC UA events for {what.job}: {seen}"

    return Judge(
        {"job": what.job, "state": what.state},
        ("opcua",),
        observe,
        lambda o: what.state in o["states"],
        phrase,
        grace_ms=100,
        tags=("opcua",),
    )


def judge_within(
    judge: Judge, record: DrillRecord, cause_ms: float, limit_ms: float, now_ms: float
) -> Verdict:
    """True at some moment in [cause_ms, cause_ms + limit_ms]: the first such moment."""
    deadline = cause_ms + limit_ms
    end = min(now_ms, deadline)
    for t in (cause_ms, *record.times(judge.channels, cause_ms, end)):
        seen = judge.observe(record, t)
        if judge.holds(seen):
            return Verdict(True, t, seen)
    last = judge.observe(record, end)
    if now_ms >= deadline + judge.grace_ms:
        return Verdict(False, end, last)
    return Verdict(None, None, last)


def judge_throughout(
    judge: Judge, record: DrillRecord, start_ms: float, for_ms: float, now_ms: float
) -> Verdict:
    """True at every moment in [start_ms, start_ms + for_ms]: fails at the first that is not."""
    end_ms = start_ms + for_ms
    end = min(now_ms, end_ms)
    record.window_ms = start_ms
    for t in (start_ms, *record.times(judge.channels, start_ms, end)):
        seen = judge.observe(record, t)
        if not judge.holds(seen):
            if now_ms < t + judge.grace_ms:
                # What made it fail may be read a moment later (the journal entry behind a
                # CMD_SEQ change): wait for it, then say what failed at that moment.
                return Verdict(None, None, seen)
            # Said as it stood once the grace passed: the register and the journal together.
            return Verdict(False, t, judge.observe(record, min(now_ms, t + judge.grace_ms)))
    last = judge.observe(record, end)
    if now_ms >= end_ms + judge.grace_ms:
        return Verdict(True, end, last)
    return Verdict(None, None, last)
