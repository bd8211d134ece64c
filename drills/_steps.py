"""A step in words: its key (`kind`), its one-line summary and how a later step names it."""

from __future__ import annotations

from typing import Any

from drills._keys import ACTIONS, EXPECTATIONS
from drills._model import (
    AlarmIs,
    ApprovalIs,
    Approve,
    Clear,
    ConsoleShows,
    CreateJob,
    DriveCall,
    Expect,
    FaultReset,
    Holds,
    Inject,
    JobCall,
    JobIs,
    Kill,
    LedgerHas,
    MesCall,
    NoCommand,
    OpcuaEventSeen,
    ResetAlarm,
    RobotIs,
    SafetyIs,
    Step,
    Stop,
    Wait,
)

# Model class -> its key, read from the parser's own table: one list of step kinds.
_ACTION_KINDS: dict[type, str] = {kind.cls: kind.key for kind in ACTIONS}
_EXPECT_KINDS: dict[type, str] = {kind.cls: kind.key for kind in EXPECTATIONS}


def step_kind(step: Step) -> str:
    """The step's key: `inject`, `wait_ms`, `expect.safety`, ..."""
    if isinstance(step.does, Expect):
        return "expect." + _EXPECT_KINDS[type(step.does.what)]
    return _ACTION_KINDS[type(step.does)]


def _fields(pairs: list[tuple[str, Any]]) -> str:
    def text(value: Any) -> str:
        if isinstance(value, bool):
            return "true" if value else "false"
        if isinstance(value, tuple | list):
            return "[" + ",".join(str(v) for v in value) + "]"
        return str(value)

    return " ".join(f"{k}={text(v)}" for k, v in pairs if v is not None and v != ())


def _action_words(step: Step) -> str:
    does = step.does
    match does:
        case Inject():
            return " ".join(["inject", does.kind, *(f"{k}={v}" for k, v in does.args.items())])
        case Clear():
            return f"clear {does.kind}"
        case Wait():
            return f"wait_ms {does.ms}"
        case CreateJob():
            job = does.job
            start = " start" if job.start else ""
            return f"job {job.id} program={job.program} runs={job.runs}{start}"
        case JobCall():
            return f"job_call {does.call} {does.id} as {does.user}"
        case Approve():
            return f"approve as {does.user}"
        case Stop():
            return f"stop as {does.user}"
        case FaultReset():
            return f"fault_reset as {does.user}"
        case DriveCall():
            return f"drive_call {does.call} {does.drive} as {does.user}"
        case ResetAlarm():
            return f"reset_alarm {does.key} as {does.user}"
        case Kill():
            return f"kill {does.service}"
        case MesCall():
            return f"mes {does.call}" + (f" {does.job.id}" if does.job else "")
    return type(does).__name__


def _expect_words(expect: Expect) -> str:
    what = expect.what
    match what:
        case SafetyIs():
            body = _fields([("ok", what.ok), ("reasons", what.reasons)])
        case AlarmIs():
            body = _fields(
                [
                    ("key", what.key),
                    ("active", what.active),
                    ("state", what.state),
                    ("latched", what.latched),
                    ("first_out", what.first_out),
                ]
            )
        case JobIs():
            body = _fields([("id", what.id), ("state", what.state), ("substate", what.substate)])
        case ApprovalIs():
            body = _fields([("state", what.state), ("refusal", what.refusal)])
        case NoCommand():
            body = ""
        case RobotIs():
            body = _fields([("mode", what.mode)])
        case LedgerHas():
            body = _fields([("action", what.action), ("outcome", what.outcome)])
        case OpcuaEventSeen():
            body = _fields([("job", what.job), ("state", what.state)])
        case ConsoleShows():
            body = _fields([("banner", what.banner)])
        case _:
            body = ""
    timing = (
        f"throughout {expect.limit_ms} ms"
        if expect.holds is Holds.THROUGHOUT
        else f"within {expect.limit_ms} ms"
    )
    kind = _EXPECT_KINDS[type(what)]
    return " ".join(p for p in ("expect", kind, body, timing) if p)


def step_summary(step: Step) -> str:
    """One line: `inject estop circuit=0`, `expect safety ok=false within 1000 ms`."""
    words = _expect_words(step.does) if isinstance(step.does, Expect) else _action_words(step)
    return f"{words} ({step.text})" if step.text else words


def cause_text(step: Step) -> str:
    """How an expectation names the action it reacts to: `inject estop (step 2)`."""
    words = _action_words(step)
    if isinstance(step.does, Inject):
        words = f"inject {step.does.kind}"
    return f"{words} (step {step.index})"
