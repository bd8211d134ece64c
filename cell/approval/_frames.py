"""Commands to the PLC gateway: the port they go through and the frames they carry.

A frame names who decided the command, for which approval and on which safety snapshot, and
until when it may be carried out; the gateway checks it again before acting. Its seq only ever
grows, also across restarts of the approval service.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

from cell._clock import Clock
from cell._types import (
    Actor,
    CellMode,
    CommandFrame,
    CommandKind,
    CommandResult,
    SafetySnapshot,
)

SOURCE_SERVICE = "cell.approval"


class CommandPort(Protocol):
    """Where a lease sends its commands: `cell.CellCommandClient` in production."""

    async def execute(
        self, kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        """Carry out one command; the gateway checks the frame again."""
        ...


class FrameIssuer:
    """Builds CommandFrames whose seq is strictly increasing, also across restarts.

    Sequence numbers are reserved durably in blocks (`reserve(count)` returns the first of a
    block the database has committed), so a restart continues above anything ever sent.
    """

    def __init__(
        self,
        clock: Clock,
        reserve: Callable[[int], int],
        *,
        deadline_s: float = 2.0,
        block: int = 64,
    ) -> None:
        self._clock = clock
        self._reserve = reserve
        self._deadline_ns = round(deadline_s * 1e9)
        self._block = block
        self._next = 0
        self._limit = 0

    def _seq(self) -> int:
        if self._next >= self._limit:
            self._next = self._reserve(self._block)
            self._limit = self._next + self._block
        seq = self._next
        self._next += 1
        return seq

    def renewed(self, frame: CommandFrame) -> CommandFrame:
        """The same command decided again now: a new seq and times, nothing else changed."""
        now_ns = self._clock.monotonic_ns()
        return dataclasses.replace(
            frame, seq=self._seq(), issued_ns=now_ns, deadline_ns=now_ns + self._deadline_ns
        )

    def frame(
        self,
        person: str,
        terminal: str,
        approval_id: str,
        safety: SafetySnapshot,
        mode: CellMode = CellMode.AUTO,
    ) -> CommandFrame:
        """A frame issued now, due within the deadline, on the given safety snapshot."""
        now_ns = self._clock.monotonic_ns()
        return CommandFrame(
            seq=self._seq(),
            issued_ns=now_ns,
            deadline_ns=now_ns + self._deadline_ns,
            mode=mode,
            source=Actor(service=SOURCE_SERVICE, person=person, terminal=terminal),
            approval_id=approval_id,
            safety_revision=safety.revision,
        )
