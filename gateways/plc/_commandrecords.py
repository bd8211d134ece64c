"""What a command comes to, and the ledger entries that record it.

A `_Verdict` is the command executor's outcome before or instead of the PLC's, a `_Receipt` what
the ledger said to one record; the builders here turn a frame, the gateway's view and a verdict
into the entry's parameters. The executor (gateways/plc/_commands.py) decides when they are
written: a moving command is recorded before its write and again with its outcome, a stop only
after its write.
"""

from __future__ import annotations

from dataclasses import dataclass

from cell import AuditEntryDraft, CommandFrame, CommandKind, CommandOutcome
from gateways.plc._poller import PlcView


@dataclass(frozen=True, slots=True)
class _Verdict:
    """An outcome before or instead of the PLC's."""

    outcome: CommandOutcome
    detail: str
    cmd_seq: int = 0
    plc_result: int = 0
    modbus_exception_code: int = 0


@dataclass(frozen=True, slots=True)
class _Receipt:
    """What the ledger said to one record: its seq, or why it failed."""

    ledger_seq: int
    error: str = ""

    @property
    def recorded(self) -> bool:
        return not self.error


def _entry(
    kind: CommandKind,
    frame: CommandFrame,
    program: int | None,
    view: PlcView,
    result: str,
    detail: str,
) -> AuditEntryDraft:
    parameters = _frame_parameters(frame, view)
    if program is not None:
        parameters["program"] = program
    parameters["detail"] = detail
    return AuditEntryDraft(
        action=f"cell.command.{kind.value}",
        result=result,
        person=frame.source.person,
        parameters=parameters,
        cell_mode=view.safety.mode.value,
        safety_revision=frame.safety_revision,
        approval_id=frame.approval_id,
    )


def _frame_parameters(frame: CommandFrame, view: PlcView) -> dict[str, object]:
    parameters: dict[str, object] = {
        "frame_seq": frame.seq,
        "source_service": frame.source.service,
        "expected_mode": frame.mode.value,
        "issued_ns": frame.issued_ns,
        "deadline_ns": frame.deadline_ns,
        "speed_override_pct": frame.speed_override_pct,
        "gateway_safety_revision": view.safety.revision,
    }
    if frame.source.terminal:
        parameters["terminal"] = frame.source.terminal
    return parameters


def _verdict_parameters(verdict: _Verdict) -> dict[str, object]:
    parameters: dict[str, object] = {"detail": verdict.detail}
    if verdict.cmd_seq:
        parameters["cmd_seq"] = verdict.cmd_seq
    if verdict.plc_result:
        parameters["plc_result"] = verdict.plc_result
    if verdict.modbus_exception_code:
        parameters["modbus_exception_code"] = verdict.modbus_exception_code
    return parameters
