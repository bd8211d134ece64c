"""Job orders as the jobs service keeps them, and the checks an order must pass to be kept."""

from __future__ import annotations

import enum
import unicodedata
from collections.abc import Mapping
from dataclasses import dataclass, field

from cell import Actor, identifier_problem
from cell._jobtypes import (
    JOB_ORDER_LIMITS,
    JobOrder,
    JobOrderLimits,
    JobParameter,
    JobResult,
    JobState,
    JobStatus,
    JobSubstate,
    Refusal,
    StateChange,
    TransitionResult,
)

# The cell's own moves are made by this actor: the service, with no person behind it.
JOBS_ACTOR = Actor(service="jobs")

# Who may relay a job request, and what the approval desk shows as `requested_via`.
VIA_BY_SERVICE = {"web": "web", "gateways.mes": "mes", "cli": "cli"}
PERSON_MAX_CHARS = 64
REASON_MAX_CHARS = 500

DONE = TransitionResult(Refusal.NONE)

# Bidirectional overrides and isolates reorder what a person reads (a "Trojan source" name).
_BIDI_CONTROLS = frozenset("\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")


class InterruptCause(enum.Enum):
    """Why a job is Interrupted; it decides what a Resume has to ask for."""

    NONE = ""
    HELD = "held"  # paused by a person; the cycle lease still stands
    SAFETY_TRIP = "safety_trip"  # the safety state went not ok while it ran
    DRIVE_PROBLEM = "drive_problem"  # a drive went missing, silent, faulted or unknown
    LEASE_LOST = "lease_lost"  # the lease died (expiry, revocation, keep-alive, fault)
    PROGRAM_STOPPED = "program_stopped"  # the robot program stopped on its own, or a hold failed
    RESTART = "restart"  # the jobs service restarted while the job ran


@dataclass(frozen=True, slots=True)
class JobRecord:
    """One job order with everything the service keeps about it; `status` is what others see."""

    seq: int  # the store's order of arrival: ties in priority go to the earliest stored
    order: JobOrder
    state: JobState
    substate: JobSubstate
    stored_at_ns: int
    runs_completed: int = 0
    parts_good: int = 0
    parts_bad: int = 0
    result: JobResult = JobResult.UNKNOWN
    started_at_ns: int = 0
    ended_at_ns: int = 0
    approval_id: str = ""
    started_by: Actor | None = None  # who allowed it to start: the requester of its approval
    resume_by: Actor | None = None  # a resume that waits for approval, and who asked for it
    cause: InterruptCause = InterruptCause.NONE
    removed_at_ns: int = 0
    history: tuple[StateChange, ...] = field(default_factory=tuple)

    @property
    def job_order_id(self) -> str:
        """The job order's id."""
        return self.order.job_order_id

    @property
    def removed(self) -> bool:
        """Taken off the job order list by Cancel or Clear."""
        return self.removed_at_ns > 0

    @property
    def runs_remaining(self) -> int:
        """Runs still to do (at least 0)."""
        return max(0, self.order.runs_planned - self.runs_completed)

    def status(self) -> JobStatus:
        """The job as the web console and the MES see it."""
        return JobStatus(
            order=self.order,
            state=self.state,
            substate=self.substate,
            runs_completed=self.runs_completed,
            parts_good=self.parts_good,
            parts_bad=self.parts_bad,
            result=self.result,
            started_at_ns=self.started_at_ns,
            ended_at_ns=self.ended_at_ns,
            approval_id=self.approval_id,
            history=self.history,
            removed=self.removed,
        )


def via_for(actor: Actor) -> str:
    """How the approval desk labels a request relayed by `actor`'s service."""
    return VIA_BY_SERVICE.get(actor.service, actor.service)


def _invalid(detail: str, field_name: str) -> TransitionResult:
    return TransitionResult(Refusal.INVALID_REQUEST, detail, field_name)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _control_character(text: str) -> str:
    """The first control character in `text` as U+XXXX, or "" when there is none."""
    for char in text:
        if unicodedata.category(char) in {"Cc", "Cs"} or char in _BIDI_CONTROLS:
            return f"U+{ord(char):04X}"
    return ""


def _text_problem(
    value: object,
    field_name: str,
    max_length: int,
    *,
    required: bool = False,
    utf8_bytes: bool = False,
) -> TransitionResult | None:
    if not isinstance(value, str):
        return _invalid(f"{field_name} must be text, not {type(value).__name__}", field_name)
    if required and not value:
        return _invalid(f"{field_name} is required", field_name)
    length = len(value.encode("utf-8", "surrogatepass")) if utf8_bytes else len(value)
    if length > max_length:
        unit = "bytes of UTF-8" if utf8_bytes else "characters"
        return _invalid(
            f"{field_name} has {length} {unit}; at most {max_length} are allowed", field_name
        )
    control = _control_character(value)
    if control:
        return _invalid(f"{field_name} contains the control character {control}", field_name)
    return None


def _id_problem(value: object, limits: JobOrderLimits) -> TransitionResult | None:
    problem = _text_problem(
        value, "job_order_id", limits.id_max_bytes, required=True, utf8_bytes=True
    )
    if problem is not None:
        return problem
    assert isinstance(value, str)
    if not value.isprintable():
        return _invalid(
            "job_order_id must be printable (no tabs, line breaks or format characters)",
            "job_order_id",
        )
    if value != value.strip():
        return _invalid("job_order_id must not begin or end with a space", "job_order_id")
    problem_text = identifier_problem(value)
    if problem_text:
        return _invalid(f"job_order_id {problem_text}", "job_order_id")
    return None


def _int_problem(value: object, field_name: str, low: int, high: int) -> TransitionResult | None:
    if not _is_int(value):
        return _invalid(f"{field_name} must be an integer, not {type(value).__name__}", field_name)
    assert isinstance(value, int)
    if not low <= value <= high:
        return _invalid(f"{field_name} {value} is outside {low}..{high}", field_name)
    return None


def _parameter_problems(parameters: object, limits: JobOrderLimits) -> list[TransitionResult]:
    if not isinstance(parameters, tuple | list):
        return [_invalid("parameters must be a list of JobParameter", "parameters")]
    if len(parameters) > limits.parameters_max:
        return [
            _invalid(
                f"{len(parameters)} parameters; at most {limits.parameters_max} are allowed",
                "parameters",
            )
        ]
    problems: list[TransitionResult] = []
    first_index: dict[str, int] = {}
    text_max = limits.parameter_text_max_bytes
    for index, parameter in enumerate(parameters):
        where = f"parameters[{index}]"
        if not isinstance(parameter, JobParameter):
            problems.append(_invalid(f"{where} must be a JobParameter", where))
            continue
        for name, required in (("key", True), ("value", False), ("unit", False)):
            problem = _text_problem(
                getattr(parameter, name),
                f"{where}.{name}",
                text_max,
                required=required,
                utf8_bytes=True,
            )
            if problem is not None:
                problems.append(problem)
        if isinstance(parameter.key, str) and parameter.key:
            if parameter.key in first_index:
                problems.append(
                    _invalid(
                        f"{where}.key {parameter.key!r} repeats "
                        f"parameters[{first_index[parameter.key]}].key",
                        f"{where}.key",
                    )
                )
            else:
                first_index[parameter.key] = index
    return problems


def known_programs(programs: Mapping[int, str]) -> str:
    """The cell's programs as a refusal names them: "1 pick-and-place, 2 palletize"."""
    return ", ".join(f"{number} {name}" for number, name in sorted(programs.items())) or "none"


def order_problems(
    order: object,
    programs: Mapping[int, str],
    now_wall_ns: int,
    limits: JobOrderLimits = JOB_ORDER_LIMITS,
) -> list[TransitionResult]:
    """Every reason `order` cannot be accepted, each naming its field; empty when it can.

    `programs` are the cell's programs, number to name (a refusal lists them)."""
    if not isinstance(order, JobOrder):
        return [_invalid(f"order must be a JobOrder, not {type(order).__name__}", "order")]
    problems: list[TransitionResult] = []

    def add(problem: TransitionResult | None) -> None:
        if problem is not None:
            problems.append(problem)

    add(_id_problem(order.job_order_id, limits))
    program_problem = _int_problem(order.program, "program", 1, 0xFFFF)
    if program_problem is None and order.program not in programs:
        program_problem = _invalid(
            f"program {order.program} is not one of the cell's programs "
            f"({known_programs(programs)})",
            "program",
        )
    add(program_problem)
    add(_int_problem(order.runs_planned, "runs_planned", 1, limits.runs_planned_max))
    add(_int_problem(order.priority, "priority", limits.priority_min, limits.priority_max))
    start_problem = _int_problem(order.start_time_ns, "start_time_ns", 0, 2**63 - 1)
    end_problem = _int_problem(order.end_time_ns, "end_time_ns", 0, 2**63 - 1)
    add(start_problem)
    add(end_problem)
    if start_problem is None and end_problem is None and order.end_time_ns:
        if order.start_time_ns and order.end_time_ns <= order.start_time_ns:
            add(_invalid("end_time_ns must be after start_time_ns", "end_time_ns"))
        elif order.end_time_ns <= now_wall_ns:
            add(_invalid("end_time_ns has already passed", "end_time_ns"))
    add(_text_problem(order.name, "name", limits.name_max_bytes, utf8_bytes=True))
    problems.extend(_parameter_problems(order.parameters, limits))
    return problems


def validate_order(
    order: object,
    programs: Mapping[int, str],
    now_wall_ns: int,
    limits: JobOrderLimits = JOB_ORDER_LIMITS,
) -> TransitionResult:
    """The first reason `order` cannot be accepted, or DONE when it can."""
    problems = order_problems(order, programs, now_wall_ns, limits)
    return problems[0] if problems else DONE


def validate_actor(actor: object) -> TransitionResult:
    """Refuse a request that does not say who asks, through which service; DONE otherwise."""
    if not isinstance(actor, Actor):
        return _invalid(f"actor must be an Actor, not {type(actor).__name__}", "actor")
    if actor.service not in VIA_BY_SERVICE:
        relays = ", ".join(sorted(VIA_BY_SERVICE))
        return _invalid(
            f"actor.service {actor.service!r} may not relay job orders (only {relays})",
            "actor.service",
        )
    problem = _text_problem(actor.person, "actor.person", PERSON_MAX_CHARS, required=True)
    if problem is not None:
        return problem
    problem = _text_problem(actor.terminal, "actor.terminal", PERSON_MAX_CHARS * 2)
    return problem if problem is not None else DONE


def validate_reason(reason: object) -> TransitionResult:
    """A comment that goes into the history and the ledger; DONE when it is acceptable."""
    problem = _text_problem(reason, "reason", REASON_MAX_CHARS)
    return problem if problem is not None else DONE
