"""Following a written command to the PLC's verdict (DESIGN §4.1, after the write).

The PLC echoes a command's CMD_SEQ in CMD_ACK_SEQ once it has scanned it, with CMD_RESULT beside
it; the follower waits for that echo (a newer stop's echo standing in for an older stop's, a
newer stop overtaking any other command), then judges the result and what the command implies:
the program echoed for a selection, the robot running after a start. The gateway never retries.
"""

from __future__ import annotations

from collections.abc import Sequence

from cell import Clock, CommandKind, CommandOutcome, RobotMode
from gateways.plc._commandrecords import _Verdict
from gateways.plc._errors import PlcError, PlcExceptionResponse, PlcLinkError
from gateways.plc._link import PlcLink
from gateways.plc._registers import (
    CMD_ACK_SEQ,
    CMD_RESULT,
    PROG_SEL_ACK,
    PROG_SEL_STATUS,
    ROBOT_MODE,
    ROBOT_MODES,
    PlcCommandResult,
    ProgSelStatus,
)
from gateways.plc._stops import _StopMarks


class _AckFollower:
    """Waits for the PLC's acknowledgement of one write and judges what it says."""

    def __init__(
        self,
        link: PlcLink,
        clock: Clock,
        stop_marks: _StopMarks,
        *,
        ack_timeout_s: float,
        start_timeout_s: float,
        ack_poll_s: float,
    ) -> None:
        self._link = link
        self._clock = clock
        self._stop_marks = stop_marks
        self._ack_timeout_ns = round(ack_timeout_s * 1e9)
        self._start_timeout_ns = round(start_timeout_s * 1e9)
        self._ack_poll_s = ack_poll_s

    async def follow(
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
                overtaken = self._stop_marks.last_write_index > write_index
                if overtaken and stop_generation is None and ack == self._stop_marks.last_seq:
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
            if stop_generation is not None and stop_generation != self._stop_marks.generation:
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
