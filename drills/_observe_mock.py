"""The mock PLC as the runner sees it: its control socket (JSON lines), polled for the registers
the drills judge and followed for its own command journal."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

from drills._model import ROBOT_MODES
from drills._observe import Recorder
from drills._results import Lane

log = logging.getLogger(__name__)

# How often the registers are read: the mock scans every 10 ms; 20 ms sees each change soon
# enough for a reaction time and keeps the mock's process cheap on two cores.
POLL_S = 0.02

# The registers a drill judges or the timeline shows.
REGISTERS = ("SAFETY_STATUS", "ROBOT_MODE", "CMD_SEQ", "STOP_CAUSE")

MODE_NAMES = {number: name for name, number in ROBOT_MODES.items()}

# SAFETY_STATUS bits whose drop the timeline names (positive logic: set means OK).
SAFETY_BITS = {
    0: "ESTOP_OK",
    1: "GUARD_DOOR_CLOSED",
    2: "GUARD_LOCKED",
    3: "LIGHT_CURTAIN_CLEAR",
    4: "SAFETY_PLC_OK",
    5: "SAFETY_RESET_REQUIRED",
    6: "SAFE_OUTPUTS_ON",
}


class MockError(Exception):
    """The mock PLC's control socket did not answer, or answered nonsense."""


class MockControl:
    """One connection to the mock's control socket; requests one at a time."""

    def __init__(self, path: str, timeout_s: float = 5.0) -> None:
        self._path = path
        self._timeout_s = timeout_s
        self._lock = asyncio.Lock()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request and read its reply (reconnecting once if the socket was lost)."""
        async with self._lock:
            for attempt in (1, 2):
                try:
                    # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a
                    # cancellation that arrives as the reply does, and the poller never ends.
                    async with asyncio.timeout(self._timeout_s):
                        return await self._exchange(message)
                except (OSError, asyncio.IncompleteReadError, TimeoutError, ValueError) as err:
                    await self._drop()
                    if attempt == 2:
                        raise MockError(f"mock PLC control socket {self._path}: {err}") from err
        raise AssertionError("unreachable")

    async def _exchange(self, message: dict[str, Any]) -> dict[str, Any]:
        if self._writer is None:
            self._reader, self._writer = await asyncio.open_unix_connection(
                self._path, limit=16 * 1024 * 1024
            )
        assert self._reader is not None
        self._writer.write(json.dumps(message).encode() + b"\n")
        await self._writer.drain()
        line = await self._reader.readline()
        if not line:
            raise asyncio.IncompleteReadError(b"", None)
        answer = json.loads(line)
        if not isinstance(answer, dict):
            raise ValueError(f"not a JSON object: {line[:100]!r}")
        return answer

    async def _drop(self) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()
        self._reader = self._writer = None

    async def aclose(self) -> None:
        """Close the connection."""
        async with self._lock:
            await self._drop()

    async def journal_next(self) -> int:
        """The index of the mock's newest journal entry (0 when none)."""
        answer = await self.request({"op": "journal", "since": 2**62})
        return int(answer.get("next", 0))


def mode_name(number: int) -> str:
    """ROBOT_MODE by name, as drill files say it."""
    return MODE_NAMES.get(number, str(number))


def dropped_bits(before: int, after: int) -> list[str]:
    """What a change of SAFETY_STATUS did, in words: `ESTOP_OK off`, `reset required`."""
    words = [
        f"{name} off"
        for bit, name in SAFETY_BITS.items()
        if bit != 5 and before >> bit & 1 > after >> bit & 1
    ]
    words += [
        f"{name} on"
        for bit, name in SAFETY_BITS.items()
        if bit != 5 and after >> bit & 1 > before >> bit & 1
    ]
    if after >> 5 & 1 and not before >> 5 & 1:
        words.append("reset required")
    elif before >> 5 & 1 and not after >> 5 & 1:
        words.append("reset done")
    return words


class MockObserver:
    """Polls the registers every POLL_S and reads new journal entries as they appear."""

    def __init__(self, control: MockControl, recorder: Recorder) -> None:
        self._control = control
        self._recorder = recorder
        self._journal_seen = 0
        self._failing = False

    async def start(self) -> None:
        """Learn where the journal stands before following it."""
        self._journal_seen = await self._control.journal_next()

    async def run(self) -> None:
        """Until cancelled."""
        while True:
            try:
                await self._poll()
                if self._failing:
                    log.info("mock PLC control socket answers again")
                    self._failing = False
            except MockError as err:
                if not self._failing:
                    log.warning("mock PLC control socket: %s", err)
                    self._failing = True
                await asyncio.sleep(0.2)
            await asyncio.sleep(POLL_S)

    async def _poll(self) -> None:
        answer = await self._control.request({"op": "status"})
        at_ns = self._recorder.clock.monotonic_ns()
        registers = answer.get("registers", {})
        values = {name: int(registers.get(name, 0)) for name in REGISTERS}
        before = self._recorder.last("mock")
        self._recorder.set("mock", values, at_ns)
        if before != values:
            self._note_change(before, values, at_ns)
        total = int(answer.get("journal", {}).get("total", 0))
        if total > self._journal_seen:
            await self._read_journal()

    def _note_change(
        self, before: dict[str, int] | None, after: dict[str, int], at_ns: int
    ) -> None:
        old = before or {name: -1 for name in REGISTERS}
        if old["ROBOT_MODE"] != after["ROBOT_MODE"]:
            self._recorder.note(
                Lane.ROBOT,
                mode_name(after["ROBOT_MODE"]),
                {"ROBOT_MODE": after["ROBOT_MODE"]},
                at_ns,
            )
        if old["SAFETY_STATUS"] != after["SAFETY_STATUS"]:
            status = after["SAFETY_STATUS"]
            dropped = dropped_bits(old["SAFETY_STATUS"], status) if before else []
            label = f"SAFETY_STATUS 0x{status:04x}" + (
                f" ({', '.join(dropped)})" if dropped else ""
            )
            self._recorder.note(
                Lane.SAFETY,
                label,
                {"SAFETY_STATUS": status, "STOP_CAUSE": after["STOP_CAUSE"], "source": "mock"},
                at_ns,
            )

    async def _read_journal(self) -> None:
        answer = await self._control.request({"op": "journal", "since": self._journal_seen})
        for entry in answer.get("entries", []):
            if not isinstance(entry, dict):
                continue
            self._journal_seen = max(self._journal_seen, int(entry.get("index", 0)))
            at_ns = int(entry.get("monotonic_ns") or self._recorder.clock.monotonic_ns())
            self._recorder.entry("journal", entry, at_ns)
            name = entry.get("command_name") or f"CMD {entry.get('command')}"
            result = str(entry.get("result"))
            label = f"{name} {result}" if result == "OK" else f"{name} refused ({result})"
            if entry.get("source") == "local":
                label = f"local {label}"
            self._recorder.note(Lane.COMMAND, label, dict(entry), at_ns)
