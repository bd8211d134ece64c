"""The PLC handshake of one command (DESIGN §4.1): choose CMD_SEQ, write, read back, follow.

A command reads CMD_SEQ under a short lock, so that two writers never pick the same number,
reserves the next one, lets the executor record it (`before_write`), writes the request and reads
it back before believing it; the ack follower (gateways/plc/_acks.py) then waits for the PLC's
verdict. A stop takes the stop lane instead: when the gateway knows CMD_SEQ it reserves the next
number without the lock and writes at once (`write_urgent`), its ledger record sent alongside
the write. A command that sees a stop come (`_StopMarks`) gives way.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Sequence

from cell import AuditEntryDraft, Clock, CommandKind, CommandOutcome
from gateways.plc._acks import _AckFollower, _exception_code
from gateways.plc._commandrecords import _Receipt, _Verdict
from gateways.plc._errors import PlcError, PlcExceptionResponse
from gateways.plc._framechecks import _BUSY_MODES
from gateways.plc._link import PlcLink
from gateways.plc._poller import PlcView
from gateways.plc._registers import (
    CMD,
    CMD_ACK_SEQ,
    CMD_SEQ,
    PROG_PAUSED,
    PROG_REQ,
    PROG_RUNNING,
    ROBOT_MODE,
    ROBOT_MODES,
    ROBOT_STATUS,
    U16_MASK,
    CommandCode,
)
from gateways.plc._stops import _stop_sending_entry, _StopInFlight, _StopMarks

_PLC_CODES: dict[CommandKind, CommandCode] = {
    CommandKind.SELECT_PROGRAM: CommandCode.SELECT_PROGRAM,
    CommandKind.START: CommandCode.START,
    CommandKind.HOLD: CommandCode.HOLD,
    CommandKind.RESUME: CommandCode.RESUME,
    CommandKind.STOP: CommandCode.STOP,
    CommandKind.HOME: CommandCode.HOME,
    CommandKind.FAULT_RESET: CommandCode.FAULT_RESET,
}
# Commands that move the robot carry the frame's speed override in the same FC16 request.
_WITH_SPEED = frozenset({CommandKind.START, CommandKind.RESUME, CommandKind.HOME})


def next_cmd_seq(current_seq: int, ack_seq: int) -> int:
    """The CMD_SEQ to write next: a change from the PLC's current value that no old ack matches."""
    seq = (current_seq + 1) & U16_MASK
    if seq == ack_seq:
        seq = (seq + 1) & U16_MASK
    return seq


class _PlcHandshake:
    """Writes commands to the PLC and follows each to its verdict; the CMD_SEQ bookkeeping."""

    def __init__(
        self,
        link: PlcLink,
        clock: Clock,
        view: Callable[[], PlcView],
        ledger: Callable[[AuditEntryDraft], Awaitable[_Receipt]],
        stop_marks: _StopMarks,
        *,
        ack_timeout_s: float,
        start_timeout_s: float,
        ack_poll_s: float,
    ) -> None:
        self._link = link
        self._view = view
        self._ledger = ledger
        self._stop_marks = stop_marks
        self._acks = _AckFollower(
            link,
            clock,
            stop_marks,
            ack_timeout_s=ack_timeout_s,
            start_timeout_s=start_timeout_s,
            ack_poll_s=ack_poll_s,
        )
        # Held from reading CMD_SEQ to reading the write back (a few ms): it keeps two writers
        # from reading the same sequence number. A stop takes it only when the gateway does not
        # know CMD_SEQ yet; otherwise it reserves the next number without waiting.
        self._seq_lock = asyncio.Lock()
        # +1 on every write of CMD_SEQ; which write a stop was (`_StopMarks`), so later ones
        # can tell.
        self._write_index = 0
        # The CMD_SEQ the PLC holds, as far as this gateway knows (None: read it first).
        self._known_cmd_seq: int | None = None
        self._last_cmd_seq = 0

    @property
    def write_index(self) -> int:
        """How many writes of CMD_SEQ there have been."""
        return self._write_index

    @property
    def last_cmd_seq(self) -> int:
        """The CMD_SEQ of the newest request that was written."""
        return self._last_cmd_seq

    async def learn_cmd_seq(self) -> bool:
        """Read CMD_SEQ when the gateway does not know it, so a stop can be written without
        reading it first; True when it is known afterwards."""
        if self._known_cmd_seq is not None:
            return True
        if not self._link.is_up:
            return False
        try:
            value = (await self._link.read_back(CMD_SEQ.address, 1))[0]
        except PlcError:
            return False
        if self._known_cmd_seq is None:
            self._known_cmd_seq = value
        return True

    async def write_stop(self, stop: _StopInFlight) -> _Verdict:
        """Write `stop` and follow it to the PLC's verdict."""
        return await self.run(CommandKind.STOP, None, 0, None, stop)

    async def run(
        self,
        kind: CommandKind,
        program: int | None,
        speed_pct: int,
        stop_generation: int | None,
        stop: _StopInFlight | None = None,
        before_write: Callable[[int], Awaitable[_Verdict | None]] | None = None,
    ) -> _Verdict:
        """Write one command and follow it to the PLC's verdict (DESIGN §4.1).

        `before_write` gets the CMD_SEQ chosen and may refuse (its verdict) before the write.

        `stop_generation` is None for a stop (which comes with its `stop` record); for anything
        else a newer stop pre-empts it. A stop does not read CMD_SEQ first when the gateway
        knows it: it writes the next number at once on the link's stop lane, so a slow PLC
        costs the stop one answer, not three.
        """
        code = _PLC_CODES[kind]
        name = kind.value

        def request(seq: int) -> tuple[int, list[int]]:
            if kind is CommandKind.SELECT_PROGRAM:
                return PROG_REQ.address, [program or 0, code, seq]
            if kind in _WITH_SPEED:
                return CMD.address, [code, seq, speed_pct]
            return CMD.address, [code, seq]

        if kind is CommandKind.STOP and self._known_cmd_seq is not None:
            # The stop's fast path takes no lock: it reserves the next number synchronously,
            # and every other writer reserves its own just as synchronously before writing.
            view = self._view()
            seq = next_cmd_seq(self._known_cmd_seq, _or(view.cmd_ack_seq, -1))
            was_stopped = view.status.known and not view.status.moving
            written = await self._write(kind, seq, request(seq), stop)
            if isinstance(written, _Verdict):
                return written
            return await self._acks.follow(
                kind, program, seq, was_stopped, written, stop_generation
            )
        async with self._seq_lock:
            if stop_generation is not None and stop_generation != self._stop_marks.generation:
                return _Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"A stop was requested before {name} was written; nothing was written.",
                )
            try:
                current_seq = (await self._link.read_back(CMD_SEQ.address, 1))[0]
                before = await self._link.read_status_block()
            except PlcExceptionResponse as err:
                return _Verdict(
                    CommandOutcome.REFUSED_BY_PLC,
                    f"The PLC refused to read CMD_SEQ with {err.refusal_text}; "
                    f"{name} was not written.",
                    modbus_exception_code=err.exception_code,
                )
            except PlcError as err:
                return _Verdict(
                    CommandOutcome.LINK_DOWN,
                    f"Reading CMD_SEQ before {name} failed ({err}); nothing was written.",
                )
            if stop_generation is not None and stop_generation != self._stop_marks.generation:
                return _Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"A stop was requested before {name} was written; nothing was written.",
                )
            # A stop may have reserved a number while these reads were on their way.
            if self._known_cmd_seq is not None and self._known_cmd_seq != current_seq:
                current_seq = self._known_cmd_seq
            seq = next_cmd_seq(current_seq, CMD_ACK_SEQ.value(before))
            if before_write is not None:
                # Reserved first: a stop on its fast path meanwhile takes the number after it.
                self._known_cmd_seq = seq
                refusal = await before_write(seq)
                if refusal is not None:
                    return refusal
            written = await self._write(kind, seq, request(seq), stop)
        if isinstance(written, _Verdict):
            return written
        was_stopped = _robot_stopped(before)
        return await self._acks.follow(kind, program, seq, was_stopped, written, stop_generation)

    async def _write(
        self,
        kind: CommandKind,
        seq: int,
        write: tuple[int, list[int]],
        stop: _StopInFlight | None,
    ) -> _Verdict | int:
        """Write one request and read it back; its write index, or why it failed."""
        name = kind.value
        address, values = write
        # Reserved before the write goes out, with no await in between: a writer that comes
        # next (a stop on its fast path) picks the number after this one, never the same.
        self._known_cmd_seq = seq
        self._write_index += 1
        write_index = self._write_index
        if stop is not None:
            stop.write_index = write_index
            self._stop_marks.last_seq = seq
            self._stop_marks.last_write_index = write_index
        try:
            if kind is CommandKind.STOP:
                if stop is not None:
                    # Recorded alongside the write, never before it: a stop does not wait for
                    # the ledger, yet a crash right after it leaves its number on record.
                    stop.sending_record = asyncio.ensure_future(
                        self._ledger(_stop_sending_entry(seq, self._view(), stop))
                    )
                await self._link.write_urgent(address, values)
            else:
                await self._link.write_block(address, values)
        except PlcExceptionResponse as err:
            return _Verdict(
                CommandOutcome.REFUSED_BY_PLC,
                f"The PLC refused the {name} write with {err.refusal_text}.",
                cmd_seq=seq,
                modbus_exception_code=err.exception_code,
            )
        except PlcError as err:
            # Whether it arrived is unknown: read CMD_SEQ again before the next write.
            if self._known_cmd_seq == seq:
                self._known_cmd_seq = None
            return _Verdict(
                CommandOutcome.LINK_DOWN,
                f"The link failed during the {name} write ({err}); the PLC may still run it.",
                cmd_seq=seq,
            )
        self._last_cmd_seq = seq
        if stop is not None:
            stop.written = True
        try:
            read_back = await self._link.read_back(address, len(values))
        except PlcError as err:
            return _Verdict(
                CommandOutcome.LINK_DOWN,
                f"{name} was written as CMD_SEQ {seq} but could not be read back ({err}); "
                "the PLC may still run it.",
                cmd_seq=seq,
                modbus_exception_code=_exception_code(err),
            )
        if list(read_back) != values and not (
            # A later writer's values there instead of ours is not a refusal of ours.
            self._write_index > write_index
        ):
            if self._known_cmd_seq == seq:
                self._known_cmd_seq = None
            return _Verdict(
                CommandOutcome.REFUSED_BY_PLC,
                f"The PLC did not keep the {name} request: wrote {values} at {address}, "
                f"read back {list(read_back)}.",
                cmd_seq=seq,
            )
        return write_index


def _robot_stopped(image: Sequence[int]) -> bool:
    robot = ROBOT_STATUS.value(image)
    mode = ROBOT_MODES.get(ROBOT_MODE.value(image))
    return (
        mode not in _BUSY_MODES and not PROG_RUNNING.is_set(robot) and not PROG_PAUSED.is_set(robot)
    )


def _or(value: int | None, default: int) -> int:
    return default if value is None else value
