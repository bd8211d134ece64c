"""The stop path of the command executor: withholding a stop is never the safe side.

A stop skips every frame check (what they would have said is recorded), does not wait behind a
command in flight (it pre-empts it through the `_StopMarks`), is written at once on the link's
stop lane by the PLC handshake (gateways/plc/_handshake.py), and is recorded after it is written,
so neither a slow PLC, a slow command nor a slow ledger can delay it. Stops racing each other are
one stop. A stop the PLC refuses with a Modbus exception (nothing of it was applied) is written
again at once and then with a short back-off, for about 2.7 s, while the link is up: a PLC that
refuses every other request (an exception storm) still gets the stop. A stop that cannot be
written (no link, or refused all that time) is logged and shown in the cell status.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol

from cell import Actor, AuditEntryDraft, Clock, CommandFrame, CommandOutcome
from gateways.plc._commandrecords import _frame_parameters, _Receipt, _Verdict, _verdict_parameters
from gateways.plc._framechecks import _FrameChecks
from gateways.plc._link import PlcLink
from gateways.plc._poller import PlcView

_log = logging.getLogger(__name__)

# The waits before each new write of a stop the PLC refused (2.67 s in all, ten writes): a PLC
# refusing half its requests lets one of ten through but for one time in a thousand.
STOP_RETRY_DELAYS_S = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.5, 0.5, 0.5)


@dataclass(slots=True)
class _StopMarks:
    """What stops leave for the commands in flight: how many were asked for, and which write
    (and CMD_SEQ) the newest one was once written."""

    # +1 at the start of every stop; a command that sees it change gives way.
    generation: int = 0
    last_seq: int = -1
    last_write_index: int = 0


@dataclass(slots=True)
class _StopInFlight:
    """The newest stop: its outcome, and which write it was once written."""

    outcome: asyncio.Future[_Verdict]
    write_index: int | None = None
    # The write went out without an error (the PLC has the request).
    written: bool = False
    # The ledger entry sent alongside the write (awaited once the stop has its outcome).
    sending_record: asyncio.Future[_Receipt] | None = None
    # Who asked for it, as the record sent alongside the write names them.
    actor: Actor | None = None
    reason: str = ""


class _StopWriter(Protocol):
    """What the stop path needs of the PLC handshake (`_PlcHandshake`)."""

    @property
    def write_index(self) -> int:
        """How many writes of CMD_SEQ there have been."""
        ...

    async def write_stop(self, stop: _StopInFlight) -> _Verdict:
        """Write `stop` and follow it to the PLC's verdict."""
        ...


class _StopPath:
    """Carries out stops: never refused, never waiting behind a command, racing stops joined."""

    def __init__(
        self,
        writer: _StopWriter,
        link: PlcLink,
        view: Callable[[], PlcView],
        checks: _FrameChecks,
        ledger: Callable[[AuditEntryDraft], Awaitable[_Receipt]],
        marks: _StopMarks,
        clock: Clock,
        on_stop_undelivered: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        self._writer = writer
        self._clock = clock
        self._link = link
        self._view = view
        self._checks = checks
        self._ledger = ledger
        self._marks = marks
        self._stop_job: _StopInFlight | None = None
        self._on_stop_undelivered = on_stop_undelivered or _nothing

    async def stop(
        self, actor: Actor, reason: str, frame: CommandFrame | None
    ) -> tuple[_Verdict, _Receipt]:
        """Deliver (or join) a stop, then record its outcome; the verdict and the receipt."""
        # Before anything else: any command not yet written or not yet acknowledged gives way.
        self._marks.generation += 1
        view = self._view()
        job = self._stop_job
        # A stop in flight covers this one when nothing was written since it was (or before it
        # will be): two stops racing are one stop, with one outcome, never a false refusal.
        joined = (
            job is not None
            and not job.outcome.done()
            and (job.write_index is None or job.write_index == self._writer.write_index)
        )
        if job is not None and joined:
            verdict = await asyncio.shield(job.outcome)
        else:
            job = _StopInFlight(
                asyncio.get_running_loop().create_future(), actor=actor, reason=reason
            )
            self._stop_job = job
            try:
                verdict = await self._deliver_stop(job)
                job.outcome.set_result(verdict)
            finally:
                # Cancelled or failed: whoever joined this stop must not wait for ever.
                if not job.outcome.done():
                    job.outcome.set_result(
                        _Verdict(CommandOutcome.ACK_TIMEOUT, "The stop was interrupted.")
                    )
        parameters: dict[str, object] = {"reason": reason, "source_service": actor.service}
        if actor.terminal:
            parameters["terminal"] = actor.terminal
        if joined:
            parameters["joined_stop_in_flight"] = True
        if frame is not None:
            parameters.update(_frame_parameters(frame, view))
            parameters.update(self._checks.stop_frame_notes(frame))
        entry = AuditEntryDraft(
            action="cell.command.stop",
            result=verdict.outcome.value,
            person=actor.person,
            parameters=parameters | _verdict_parameters(verdict),
            cell_mode=view.safety.mode.value,
            safety_revision=frame.safety_revision if frame else view.safety.revision,
            approval_id=frame.approval_id if frame else "",
        )
        # Recorded after the write: a stop never waits for the ledger, and still runs without it.
        receipt = await self._ledger(entry)
        return verdict, receipt

    async def _deliver_stop(self, job: _StopInFlight) -> _Verdict:
        """Write the stop; a stop that cannot be written is logged and alarmed, never quiet."""
        if not self._link.is_up:
            verdict = _Verdict(
                CommandOutcome.LINK_DOWN,
                "The link to the PLC is down; the stop could not be written. Stop the cell at "
                "its own panel.",
            )
        else:
            verdict = await self._write_until_taken(job)
        if job.sending_record is not None:
            await job.sending_record
        if not job.written:
            _log.error("a stop could not be written to the PLC: %s", verdict.detail)
            await self._on_stop_undelivered()
        return verdict

    async def _write_until_taken(self, job: _StopInFlight) -> _Verdict:
        """Write the stop; write it again while the PLC refuses it and the link stays up."""
        verdict = await self._writer.write_stop(job)
        sent_records: list[asyncio.Future[_Receipt]] = []
        refusals = 0
        for delay_s in STOP_RETRY_DELAYS_S:
            if job.written or verdict.outcome is not CommandOutcome.REFUSED_BY_PLC:
                break
            if not self._link.is_up:
                break
            refusals += 1
            if refusals == 1:
                _log.warning("the PLC refused the stop (%s); writing it again", verdict.detail)
            if job.sending_record is not None:
                # Each write has its own "sending" entry; all are awaited once it is over.
                sent_records.append(job.sending_record)
            await self._clock.sleep(delay_s)
            verdict = await self._writer.write_stop(job)
        if refusals and job.written:
            _log.warning("the stop was written after the PLC refused it %d times", refusals)
        for record in sent_records:
            await record
        return verdict


async def _nothing() -> None:
    return None


def _stop_sending_entry(seq: int, view: PlcView, stop: _StopInFlight) -> AuditEntryDraft:
    actor = stop.actor or Actor(service="")
    return AuditEntryDraft(
        action="cell.command.stop",
        result="sending",
        person=actor.person,
        parameters={
            "cmd_seq": seq,
            "reason": stop.reason,
            "source_service": actor.service,
            "detail": "The stop is being written to the PLC.",
        },
        cell_mode=view.safety.mode.value,
        safety_revision=view.safety.revision,
    )
