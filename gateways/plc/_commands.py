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
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass

from cell import (
    Actor,
    AuditEntryDraft,
    CellMode,
    Clock,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    CommandResult,
    RobotMode,
)
from gateways.plc._errors import PlcError, PlcExceptionResponse, PlcLinkError
from gateways.plc._link import PlcLink
from gateways.plc._poller import PlcView
from gateways.plc._registers import (
    CMD,
    CMD_ACK_SEQ,
    CMD_RESULT,
    CMD_SEQ,
    PROG_PAUSED,
    PROG_REQ,
    PROG_RUNNING,
    PROG_SEL_ACK,
    PROG_SEL_STATUS,
    ROBOT_MODE,
    ROBOT_MODES,
    ROBOT_STATUS,
    U16_MASK,
    CommandCode,
    PlcCommandResult,
    ProgSelStatus,
)
from gateways.plc._safety import DEFAULT_DATA_AGE_LIMIT_MS

_log = logging.getLogger(__name__)

DEFAULT_ACK_TIMEOUT_S = 0.5
# START is acknowledged at once but ROBOT_MODE follows a scan or two later; allow more.
DEFAULT_START_TIMEOUT_S = 1.0
DEFAULT_ACK_POLL_S = 0.005

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]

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
_NEEDS_READY_ROBOT = frozenset({CommandKind.SELECT_PROGRAM, CommandKind.START})
_BUSY_MODES = frozenset({RobotMode.RUNNING, RobotMode.HELD})


def next_cmd_seq(current_seq: int, ack_seq: int) -> int:
    """The CMD_SEQ to write next: a change from the PLC's current value that no old ack matches."""
    seq = (current_seq + 1) & U16_MASK
    if seq == ack_seq:
        seq = (seq + 1) & U16_MASK
    return seq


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


@dataclass(frozen=True, slots=True)
class _Verdict:
    """An outcome before or instead of the PLC's."""

    outcome: CommandOutcome
    detail: str
    cmd_seq: int = 0
    plc_result: int = 0
    modbus_exception_code: int = 0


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


@dataclass(frozen=True, slots=True)
class _Receipt:
    """What the ledger said to one record: its seq, or why it failed."""

    ledger_seq: int
    error: str = ""

    @property
    def recorded(self) -> bool:
        return not self.error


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
        self._link = link
        self._clock = clock
        self._view = view
        self._record = record
        self._ack_timeout_ns = round(ack_timeout_s * 1e9)
        self._start_timeout_ns = round(start_timeout_s * 1e9)
        self._ack_poll_s = ack_poll_s
        self._data_age_limit_ms = data_age_limit_ms
        self._last_frame_seq: dict[str, int] = {}
        # Held for a whole handshake: one moving command in flight at a time.
        self._command_lock = asyncio.Lock()
        # Held from reading CMD_SEQ to reading the write back (a few ms): it keeps two writers
        # from reading the same sequence number. A stop takes it only when the gateway does not
        # know CMD_SEQ yet; otherwise it reserves the next number without waiting.
        self._seq_lock = asyncio.Lock()
        # +1 at the start of every stop; a command that sees it change gives way.
        self._stop_generation = 0
        self._last_stop_seq = -1
        # +1 on every write of CMD_SEQ; which write a stop was, so later ones can tell.
        self._write_index = 0
        self._last_stop_write_index = 0
        self._stop_job: _StopInFlight | None = None
        # The CMD_SEQ the PLC holds, as far as this gateway knows (None: read it first).
        self._known_cmd_seq: int | None = None
        self._on_stop_undelivered = on_stop_undelivered or _nothing
        self._in_flight = ""
        self._commands = 0
        self._accepted = 0
        self._rejected = 0
        self._stops = 0
        self._audit_failures = 0
        self._last_cmd_seq = 0

    def statistics(self) -> CommandStatistics:
        """Counters for the console and /metrics."""
        return CommandStatistics(
            commands=self._commands,
            accepted=self._accepted,
            rejected=self._rejected,
            stops=self._stops,
            audit_failures=self._audit_failures,
            in_flight=self._in_flight,
            last_cmd_seq=self._last_cmd_seq,
        )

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
        stop_generation = self._stop_generation
        verdict = self._check_frame(kind, frame, program, now_ns) or self._check_state(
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

    # -- checks ----------------------------------------------------------------------------

    def _check_frame(
        self, kind: CommandKind, frame: CommandFrame, program: int | None, now_ns: int
    ) -> _Verdict | None:
        """Malformed, late or replayed frames; the seq is consumed once it passes this."""
        invalid = _malformed(kind, frame, program)
        if invalid:
            return _Verdict(CommandOutcome.INVALID, invalid)
        if now_ns > frame.deadline_ns:
            late_ms = (now_ns - frame.deadline_ns) / 1e6
            return _Verdict(
                CommandOutcome.REJECTED_LATE,
                f"The frame's deadline passed {late_ms:.1f} ms ago; nothing was written.",
            )
        if frame.issued_ns > now_ns:
            return _Verdict(
                CommandOutcome.REJECTED_LATE,
                "The frame claims to be issued in the future; nothing was written.",
            )
        last_seq = self._last_frame_seq.get(frame.source.service)
        if last_seq is not None and frame.seq <= last_seq:
            return _Verdict(
                CommandOutcome.REJECTED_REPLAYED,
                f"Frame seq {frame.seq} from {frame.source.service} is not above the last seen "
                f"({last_seq}); nothing was written.",
            )
        self._last_frame_seq[frame.source.service] = frame.seq
        return None

    def _check_state(
        self, kind: CommandKind, frame: CommandFrame, view: PlcView, now_ns: int
    ) -> _Verdict | None:
        """Checks against the cell's state now: safety, mode, readiness and the link."""
        safety = view.safety
        if kind is not CommandKind.STOP:
            if frame.safety_revision < view.degraded_at_revision:
                return _Verdict(
                    CommandOutcome.REJECTED_STALE_SAFETY,
                    f"The decision was made on safety revision {frame.safety_revision}, but "
                    f"safety degraded at revision {view.degraded_at_revision}; nothing was "
                    "written.",
                )
            if frame.safety_revision > safety.revision:
                return _Verdict(
                    CommandOutcome.REJECTED_STALE_SAFETY,
                    f"Safety revision {frame.safety_revision} was never published by this "
                    f"gateway (current {safety.revision}); nothing was written.",
                )
            # An unknown mode is not a mismatch: it makes the snapshot not ok, reported below.
            if safety.mode is not CellMode.UNKNOWN and frame.mode is not safety.mode:
                return _Verdict(
                    CommandOutcome.REJECTED_WRONG_MODE,
                    f"The frame expects mode {frame.mode.value}, the cell is in "
                    f"{safety.mode.value}; nothing was written.",
                )
            if not safety.link_up:
                failure = view.read_failure or "no status read has succeeded"
                return _Verdict(
                    CommandOutcome.LINK_DOWN,
                    f"No working link to the PLC ({failure}); nothing was written.",
                    modbus_exception_code=view.read_exception_code,
                )
            age_ms = (now_ns - view.polled_at_ns) // 1_000_000
            if view.polled_at_ns == 0 or age_ms > self._data_age_limit_ms:
                return _Verdict(
                    CommandOutcome.REJECTED_UNSAFE,
                    f"The newest safety data is {age_ms} ms old; nothing was written.",
                )
            if not safety.ok:
                reasons = "; ".join(reason.text for reason in safety.reasons)
                if safety.detail:
                    reasons += f": {safety.detail}"
                return _Verdict(
                    CommandOutcome.REJECTED_UNSAFE,
                    f"Safety is not ok ({reasons}); nothing was written.",
                    modbus_exception_code=view.read_exception_code,
                )
            if kind in _NEEDS_READY_ROBOT:
                missing = _not_ready(view)
                if missing:
                    return _Verdict(
                        CommandOutcome.REJECTED_NOT_READY,
                        f"The robot is not ready ({missing}); nothing was written.",
                    )
        if not self._link.is_up:
            return _Verdict(
                CommandOutcome.LINK_DOWN, "The link to the PLC is down; nothing was written."
            )
        return None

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
            entry = self._entry(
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
            return self._recheck(kind, frame, self._view(), now_ns, stop_generation)

        verdict = await self._handshake(
            kind, program, frame.speed_override_pct, stop_generation, before_write=record
        )
        if verdict.outcome is CommandOutcome.REJECTED_AUDIT_UNAVAILABLE:
            self._rejected += 1
            return CommandResult(verdict.outcome, verdict.detail)
        if not dispatch_seq:  # refused before a number was chosen (CMD_SEQ unreadable)
            return await self._reject(kind, frame, program, verdict, view)
        return await self._finish(kind, frame, program, verdict, view, dispatch_seq)

    def _recheck(
        self,
        kind: CommandKind,
        frame: CommandFrame,
        view: PlcView,
        now_ns: int,
        stop_generation: int,
    ) -> _Verdict | None:
        if now_ns > frame.deadline_ns:
            return _Verdict(
                CommandOutcome.REJECTED_LATE,
                "The deadline passed while the command was being recorded; nothing was written.",
            )
        if stop_generation != self._stop_generation:
            return _Verdict(
                CommandOutcome.REJECTED_NOT_READY,
                "A stop was requested while the command was being prepared; nothing was written.",
            )
        return self._check_state(kind, frame, view, now_ns)

    async def _handshake(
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
            return await self._follow(kind, program, seq, was_stopped, written, stop_generation)
        async with self._seq_lock:
            if stop_generation is not None and stop_generation != self._stop_generation:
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
            if stop_generation is not None and stop_generation != self._stop_generation:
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
        return await self._follow(kind, program, seq, was_stopped, written, stop_generation)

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
            self._last_stop_seq = seq
            self._last_stop_write_index = write_index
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

    async def _follow(
        self,
        kind: CommandKind,
        program: int | None,
        seq: int,
        was_stopped: bool,
        write_index: int,
        stop_generation: int | None,
    ) -> _Verdict:
        """Wait for CMD_ACK_SEQ == seq and judge CMD_RESULT (and what the command implies)."""
        name = kind.value
        deadline_ns = self._clock.monotonic_ns() + self._ack_timeout_ns
        exception_code = 0
        while True:
            image: Sequence[int] | None = None
            try:
                image = await self._link.read_status_block()
            except PlcLinkError as err:
                return _Verdict(
                    CommandOutcome.LINK_DOWN,
                    f"{name} was written as CMD_SEQ {seq}, then the link failed before the "
                    f"acknowledgement ({err}); the PLC may still run it.",
                    cmd_seq=seq,
                )
            except PlcError as err:
                exception_code = _exception_code(err) or exception_code
            if image is not None:
                ack = CMD_ACK_SEQ.value(image)
                if ack == seq:
                    break
                # A stop written after this command: the PLC may have scanned only the newer
                # number, so this one's echo never comes.
                overtaken = self._last_stop_write_index > write_index
                if overtaken and stop_generation is None and ack == self._last_stop_seq:
                    # A newer stop overtook this one before the PLC scanned: same effect.
                    seq = ack
                    break
                if overtaken and stop_generation is not None:
                    return _Verdict(
                        CommandOutcome.ACK_TIMEOUT,
                        f"A stop overtook {name} (CMD_SEQ {seq}) before the PLC acknowledged it.",
                        cmd_seq=seq,
                    )
            if self._clock.monotonic_ns() >= deadline_ns:
                return _Verdict(
                    CommandOutcome.ACK_TIMEOUT,
                    f"The PLC did not acknowledge {name} (CMD_SEQ {seq}) within "
                    f"{self._ack_timeout_ns // 1_000_000} ms; the gateway does not retry.",
                    cmd_seq=seq,
                    modbus_exception_code=exception_code,
                )
            await self._clock.sleep(self._ack_poll_s)
        return await self._judge(kind, program, seq, was_stopped, image, stop_generation)

    async def _judge(
        self,
        kind: CommandKind,
        program: int | None,
        seq: int,
        was_stopped: bool,
        image: Sequence[int],
        stop_generation: int | None,
    ) -> _Verdict:
        name = kind.value
        result = CMD_RESULT.value(image)
        if result != PlcCommandResult.OK:
            if kind is CommandKind.STOP and was_stopped:
                return _Verdict(CommandOutcome.ACCEPTED, "The robot was already stopped.", seq)
            text = _result_text(result)
            if kind is CommandKind.SELECT_PROGRAM:
                text += f", selection {_sel_status_text(PROG_SEL_STATUS.value(image))}"
            return _Verdict(
                CommandOutcome.REFUSED_BY_PLC,
                f"The PLC refused {name} (CMD_SEQ {seq}): {text}.",
                cmd_seq=seq,
                plc_result=result,
            )
        if kind is CommandKind.SELECT_PROGRAM:
            echoed = PROG_SEL_ACK.value(image)
            if echoed != program:
                return _Verdict(
                    CommandOutcome.REFUSED_BY_PLC,
                    f"The PLC acknowledged the selection but echoes program {echoed}, not "
                    f"{program}.",
                    cmd_seq=seq,
                    plc_result=result,
                )
            return _Verdict(CommandOutcome.ACCEPTED, f"Program {program} is selected.", seq)
        if kind is CommandKind.START:
            return await self._await_running(seq, image, stop_generation)
        if kind is CommandKind.STOP:
            detail = "The robot was already stopped." if was_stopped else "The robot stopped."
            return _Verdict(CommandOutcome.ACCEPTED, detail, seq)
        return _Verdict(CommandOutcome.ACCEPTED, f"The PLC carried out {name}.", seq)

    async def _await_running(
        self, seq: int, image: Sequence[int], stop_generation: int | None
    ) -> _Verdict:
        deadline_ns = self._clock.monotonic_ns() + self._start_timeout_ns
        while True:
            mode = ROBOT_MODES.get(ROBOT_MODE.value(image))
            if mode is RobotMode.RUNNING:
                return _Verdict(CommandOutcome.ACCEPTED, "The robot is running.", seq)
            if stop_generation is not None and stop_generation != self._stop_generation:
                return _Verdict(
                    CommandOutcome.ACCEPTED,
                    "The PLC accepted start; a stop followed before the robot reported running.",
                    seq,
                )
            if self._clock.monotonic_ns() >= deadline_ns:
                shown = mode.value if mode is not None else str(ROBOT_MODE.value(image))
                return _Verdict(
                    CommandOutcome.ACK_TIMEOUT,
                    f"The PLC accepted start (CMD_SEQ {seq}) but the robot is {shown} after "
                    f"{self._start_timeout_ns // 1_000_000} ms.",
                    cmd_seq=seq,
                )
            await self._clock.sleep(self._ack_poll_s)
            try:
                image = await self._link.read_status_block()
            except PlcError as err:
                return _Verdict(
                    CommandOutcome.LINK_DOWN,
                    f"The PLC accepted start (CMD_SEQ {seq}), then the status read failed ({err}).",
                    cmd_seq=seq,
                    modbus_exception_code=_exception_code(err),
                )

    # -- stops -----------------------------------------------------------------------------

    async def _stop(self, actor: Actor, reason: str, frame: CommandFrame | None) -> CommandResult:
        self._stops += 1
        # Before anything else: any command not yet written or not yet acknowledged gives way.
        self._stop_generation += 1
        view = self._view()
        job = self._stop_job
        # A stop in flight covers this one when nothing was written since it was (or before it
        # will be): two stops racing are one stop, with one outcome, never a false refusal.
        joined = (
            job is not None
            and not job.outcome.done()
            and (job.write_index is None or job.write_index == self._write_index)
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
            parameters.update(self._stop_frame_notes(frame))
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
        return self._result(verdict, receipt)

    async def _deliver_stop(self, job: _StopInFlight) -> _Verdict:
        """Write the stop; a stop that cannot be written is logged and alarmed, never quiet."""
        if not self._link.is_up:
            verdict = _Verdict(
                CommandOutcome.LINK_DOWN,
                "The link to the PLC is down; the stop could not be written. Stop the cell at "
                "its own panel.",
            )
        else:
            verdict = await self._handshake(CommandKind.STOP, None, 0, None, job)
        if job.sending_record is not None:
            await job.sending_record
        if not job.written:
            _log.error("a stop could not be written to the PLC: %s", verdict.detail)
            await self._on_stop_undelivered()
        return verdict

    def _stop_frame_notes(self, frame: CommandFrame) -> dict[str, object]:
        """What the frame checks would have said; recorded, never a reason to withhold a stop."""
        notes: dict[str, object] = {}
        now_ns = self._clock.monotonic_ns()
        if now_ns > frame.deadline_ns:
            notes["frame_late_ms"] = round((now_ns - frame.deadline_ns) / 1e6, 1)
        last_seq = self._last_frame_seq.get(frame.source.service)
        if last_seq is not None and frame.seq <= last_seq:
            notes["frame_seq_reused"] = True
        else:
            self._last_frame_seq[frame.source.service] = frame.seq
        return notes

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
        entry = self._entry(kind, frame, program, view, verdict.outcome.value, verdict.detail)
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
        entry = self._entry(kind, frame, program, view, verdict.outcome.value, verdict.detail)
        entry.parameters.update(_verdict_parameters(verdict))
        if dispatch_seq:
            entry.parameters["dispatch_ledger_seq"] = dispatch_seq
        receipt = await self._ledger(entry)
        return self._result(verdict, receipt)

    def _entry(
        self,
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


async def _nothing() -> None:
    return None


def _or(value: int | None, default: int) -> int:
    return default if value is None else value


def _malformed(kind: CommandKind, frame: CommandFrame, program: int | None) -> str:
    if frame.seq <= 0:
        return f"Frame seq must be positive, got {frame.seq}."
    if not frame.source.service:
        return "The frame names no source service."
    if kind is CommandKind.SELECT_PROGRAM and (program is None or not 0 < program <= U16_MASK):
        return f"Program selection needs a program number 1..{U16_MASK}, got {program}."
    if kind is not CommandKind.SELECT_PROGRAM and program is not None:
        return f"Only program selection takes a program number, {kind.value} got {program}."
    if not 0 <= frame.speed_override_pct <= 100:
        return f"Speed override must be 0..100 %, got {frame.speed_override_pct}."
    return ""


def _not_ready(view: PlcView) -> str:
    status = view.status
    missing = []
    if not status.cmd_enabled:
        missing.append("remote commands not enabled")
    if not status.sys_ready:
        missing.append("robot system not ready")
    if status.robot_mode in _BUSY_MODES or status.program_running or status.program_paused:
        missing.append(f"robot is {status.robot_mode.value}")
    return ", ".join(missing)


def _robot_stopped(image: Sequence[int]) -> bool:
    robot = ROBOT_STATUS.value(image)
    mode = ROBOT_MODES.get(ROBOT_MODE.value(image))
    return (
        mode not in _BUSY_MODES and not PROG_RUNNING.is_set(robot) and not PROG_PAUSED.is_set(robot)
    )


def _result_text(result: int) -> str:
    try:
        return PlcCommandResult(result).text
    except ValueError:
        return f"unknown result {result}"


def _sel_status_text(status: int) -> str:
    try:
        return ProgSelStatus(status).name.lower().replace("_", " ")
    except ValueError:
        return f"status {status}"


def _exception_code(err: PlcError) -> int:
    return err.exception_code if isinstance(err, PlcExceptionResponse) else 0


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


def _verdict_parameters(verdict: _Verdict) -> dict[str, object]:
    parameters: dict[str, object] = {"detail": verdict.detail}
    if verdict.cmd_seq:
        parameters["cmd_seq"] = verdict.cmd_seq
    if verdict.plc_result:
        parameters["plc_result"] = verdict.plc_result
    if verdict.modbus_exception_code:
        parameters["modbus_exception_code"] = verdict.modbus_exception_code
    return parameters
