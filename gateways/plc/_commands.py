"""The command executor: frame checks at execution time, the PLC handshake, and the audit trail.

Every command is checked when it is about to run, never queued: a frame that is malformed,
late, replayed, made on safety older than the last degradation, for the wrong mode, while
unsafe, while the robot is not ready or while the link is down is rejected with its own
outcome, and nothing is written. Every accept and every reject is recorded in the ledger; a
moving command whose record cannot be written is not executed (fail closed).

Stops are different on purpose: withholding a stop is never the safe side. A stop skips every
frame check (deadline, sequence, safety: what they would have said is recorded), does not wait
behind a command in flight (it pre-empts it), is written at once on the link's stop lane without
reading CMD_SEQ first when the gateway knows it, and is recorded after it is written, so neither
a slow PLC, a slow command nor a slow ledger can delay it. Stops racing each other are one stop.
A stop that cannot be written (no link) is logged and shown in the cell status (an alarm).

`CommandExecutor` keeps the order of these steps; the steps live beside it: the frame and state
checks in gateways/plc/_framechecks.py, the PLC handshake (CMD_SEQ, write, read-back) in
gateways/plc/_handshake.py and the following of the ack in gateways/plc/_acks.py, the stop path
in gateways/plc/_stops.py, the verdicts and ledger entries in gateways/plc/_commandrecords.py.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from cell import (
    Actor,
    AuditEntryDraft,
    Clock,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    CommandResult,
)
from gateways.plc._commandrecords import _entry, _Receipt, _Verdict, _verdict_parameters
from gateways.plc._framechecks import _FrameChecks
from gateways.plc._handshake import _PlcHandshake
from gateways.plc._link import PlcLink
from gateways.plc._poller import PlcView
from gateways.plc._safety import DEFAULT_DATA_AGE_LIMIT_MS
from gateways.plc._stops import _StopMarks, _StopPath

_log = logging.getLogger(__name__)

DEFAULT_ACK_TIMEOUT_S = 0.5
# START is acknowledged at once but ROBOT_MODE follows a scan or two later; allow more.
DEFAULT_START_TIMEOUT_S = 1.0
DEFAULT_ACK_POLL_S = 0.005

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]


@dataclass(frozen=True, slots=True)
class CommandStatistics:
    """Counters of the command executor, for the console and /metrics."""

    commands: int
    accepted: int
    rejected: int
    stops: int
    audit_failures: int
    in_flight: str
    last_cmd_seq: int


class CommandExecutor:
    """Carries out cell commands on the PLC, checking each frame at execution time."""

    def __init__(
        self,
        link: PlcLink,
        clock: Clock,
        view: Callable[[], PlcView],
        record: Recorder,
        *,
        ack_timeout_s: float = DEFAULT_ACK_TIMEOUT_S,
        start_timeout_s: float = DEFAULT_START_TIMEOUT_S,
        ack_poll_s: float = DEFAULT_ACK_POLL_S,
        data_age_limit_ms: int = DEFAULT_DATA_AGE_LIMIT_MS,
        on_stop_undelivered: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        self._clock = clock
        self._view = view
        self._record = record
        self._stop_marks = _StopMarks()
        self._checks = _FrameChecks(link, clock, data_age_limit_ms)
        self._handshake = _PlcHandshake(
            link,
            clock,
            view,
            self._ledger,
            self._stop_marks,
            ack_timeout_s=ack_timeout_s,
            start_timeout_s=start_timeout_s,
            ack_poll_s=ack_poll_s,
        )
        self._stop_path = _StopPath(
            self._handshake,
            link,
            view,
            self._checks,
            self._ledger,
            self._stop_marks,
            clock,
            on_stop_undelivered,
        )
        # Held for a whole handshake: one moving command in flight at a time.
        self._command_lock = asyncio.Lock()
        self._in_flight = ""
        self._commands = 0
        self._accepted = 0
        self._rejected = 0
        self._stops = 0
        self._audit_failures = 0

    def statistics(self) -> CommandStatistics:
        """Counters for the console and /metrics."""
        return CommandStatistics(
            commands=self._commands,
            accepted=self._accepted,
            rejected=self._rejected,
            stops=self._stops,
            audit_failures=self._audit_failures,
            in_flight=self._in_flight,
            last_cmd_seq=self._handshake.last_cmd_seq,
        )

    async def learn_cmd_seq(self) -> bool:
        """Read CMD_SEQ when the gateway does not know it, so a stop can be written without
        reading it first; True when it is known afterwards."""
        return await self._handshake.learn_cmd_seq()

    async def execute(
        self, kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        """Check `frame` now and, if it passes, carry the command out over the PLC handshake."""
        self._commands += 1
        if kind is CommandKind.STOP:
            # Never refused for its deadline, its sequence number or safety: withholding a stop
            # is never the safe side. What the checks would have said goes into the ledger.
            return await self._stop(frame.source, "stop command", frame)
        now_ns = self._clock.monotonic_ns()
        view = self._view()
        stop_generation = self._stop_marks.generation
        checks = self._checks
        verdict = checks.check_frame(kind, frame, program, now_ns) or checks.check_state(
            kind, frame, view, now_ns
        )
        if verdict is not None:
            return await self._reject(kind, frame, program, verdict, view)
        if self._command_lock.locked():
            busy = _Verdict(
                CommandOutcome.REJECTED_NOT_READY,
                f"Another command ({self._in_flight}) is still in flight; nothing was written.",
            )
            return await self._reject(kind, frame, program, busy, view)
        async with self._command_lock:
            self._in_flight = kind.value
            try:
                return await self._dispatch(kind, frame, program, view, stop_generation)
            finally:
                self._in_flight = ""

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """A normal cycle stop: no approval, no waiting behind other commands, idempotent."""
        self._commands += 1
        return await self._stop(actor, reason, None)

    # -- moving commands -------------------------------------------------------------------

    async def _dispatch(
        self,
        kind: CommandKind,
        frame: CommandFrame,
        program: int | None,
        view: PlcView,
        stop_generation: int,
    ) -> CommandResult:
        dispatch_seq = 0

        async def record(seq: int) -> _Verdict | None:
            # Recorded with the CMD_SEQ it will carry, after the number is chosen and before
            # anything is written: a command the ledger cannot hold does not run, and a crash
            # right after the write still leaves the ledger saying which number it was.
            nonlocal dispatch_seq
            entry = _entry(
                kind, frame, program, self._view(), "dispatched", "Passed the frame checks."
            )
            entry.parameters["cmd_seq"] = seq
            receipt = await self._ledger(entry)
            if not receipt.recorded:
                return _Verdict(
                    CommandOutcome.REJECTED_AUDIT_UNAVAILABLE,
                    "Not executed: the audit ledger could not record the command "
                    f"({receipt.error}).",
                )
            dispatch_seq = receipt.ledger_seq
            # The ledger call took time: check again what might have changed meanwhile.
            now_ns = self._clock.monotonic_ns()
            stopped = stop_generation != self._stop_marks.generation
            return self._checks.recheck(kind, frame, self._view(), now_ns, stopped)

        verdict = await self._handshake.run(
            kind, program, frame.speed_override_pct, stop_generation, before_write=record
        )
        if verdict.outcome is CommandOutcome.REJECTED_AUDIT_UNAVAILABLE:
            self._rejected += 1
            return CommandResult(verdict.outcome, verdict.detail)
        if not dispatch_seq:  # refused before a number was chosen (CMD_SEQ unreadable)
            return await self._reject(kind, frame, program, verdict, view)
        return await self._finish(kind, frame, program, verdict, view, dispatch_seq)

    # -- stops -----------------------------------------------------------------------------

    async def _stop(self, actor: Actor, reason: str, frame: CommandFrame | None) -> CommandResult:
        self._stops += 1
        verdict, receipt = await self._stop_path.stop(actor, reason, frame)
        return self._result(verdict, receipt)

    # -- audit -----------------------------------------------------------------------------

    async def _finish(
        self,
        kind: CommandKind,
        frame: CommandFrame,
        program: int | None,
        verdict: _Verdict,
        view: PlcView,
        dispatch_seq: int,
    ) -> CommandResult:
        entry = _entry(kind, frame, program, view, verdict.outcome.value, verdict.detail)
        entry.parameters.update(_verdict_parameters(verdict))
        entry.parameters["dispatch_ledger_seq"] = dispatch_seq
        receipt = await self._ledger(entry)
        if not receipt.recorded:
            # The command already ran; point at the dispatch record, which did get written.
            receipt = _Receipt(dispatch_seq, receipt.error)
        return self._result(verdict, receipt)

    async def _reject(
        self,
        kind: CommandKind,
        frame: CommandFrame,
        program: int | None,
        verdict: _Verdict,
        view: PlcView,
        dispatch_seq: int = 0,
    ) -> CommandResult:
        entry = _entry(kind, frame, program, view, verdict.outcome.value, verdict.detail)
        entry.parameters.update(_verdict_parameters(verdict))
        if dispatch_seq:
            entry.parameters["dispatch_ledger_seq"] = dispatch_seq
        receipt = await self._ledger(entry)
        return self._result(verdict, receipt)

    async def _ledger(self, entry: AuditEntryDraft) -> _Receipt:
        try:
            return _Receipt(int(await self._record(entry)))
        except Exception as err:
            self._audit_failures += 1
            _log.error("audit record of %s (%s) failed: %r", entry.action, entry.result, err)
            return _Receipt(0, repr(err))

    def _result(self, verdict: _Verdict, receipt: _Receipt) -> CommandResult:
        if verdict.outcome is CommandOutcome.ACCEPTED:
            self._accepted += 1
        else:
            self._rejected += 1
        detail = verdict.detail
        if not receipt.recorded:
            detail += " The audit record of this outcome failed."
        return CommandResult(
            outcome=verdict.outcome,
            detail=detail,
            plc_result=verdict.plc_result,
            modbus_exception_code=verdict.modbus_exception_code,
            ledger_seq=receipt.ledger_seq,
        )
