"""Drive commands: checked at execution, recorded before anything is sent, then the 402 walk.

`DriveCommandExecutor` is the DriveCommandHandler the DriveCommand capability serves (to the
approval service alone). Enable walks the CiA 402 machine by controlword (shutdown, switch on,
enable operation), each step an SDO write of 0x6040 and a wait for the statusword, bounded;
it is accepted only once Operation enabled is reached. Disable (shutdown) is never refused but
for an unknown drive, not even when the ledger cannot record it, and it stops an enable walk in
flight. Fault reset is the controlword's bit 7 rising edge and a wait for Switch on disabled; it
also clears a latched heartbeat loss once the heartbeat is back and starts the node by NMT if
it is not operational.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import struct
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from cell import (
    AuditEntryDraft,
    Cia402State,
    Clock,
    CommandFrame,
    CommandOutcome,
    CommandResult,
    DriveAction,
    NmtState,
)
from gateways.canopen._bus import BusDown, SdoNoAnswer, SdoRefused
from gateways.canopen._checks import CellView, DriveFrameChecks, Verdict
from gateways.canopen._nodes import DriveTracker
from gateways.canopen._objects import CONTROLWORD
from gateways.canopen._supervisor import DriveSupervisor

_log = logging.getLogger(__name__)

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]
DEFAULT_STEP_TIMEOUT_S = 0.5
# Without a TPDO within this, the walk reads the statusword by SDO.
STATUSWORD_READ_AFTER_S = 0.05

CW_DISABLE_VOLTAGE = 0x0000
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080

# The enable walk: from each state, the controlword that moves on and the state it leads to.
_ENABLE_STEPS: dict[Cia402State, tuple[int, Cia402State]] = {
    Cia402State.QUICK_STOP_ACTIVE: (CW_DISABLE_VOLTAGE, Cia402State.SWITCH_ON_DISABLED),
    Cia402State.SWITCH_ON_DISABLED: (CW_SHUTDOWN, Cia402State.READY_TO_SWITCH_ON),
    Cia402State.READY_TO_SWITCH_ON: (CW_SWITCH_ON, Cia402State.SWITCHED_ON),
    Cia402State.SWITCHED_ON: (CW_ENABLE_OPERATION, Cia402State.OPERATION_ENABLED),
}
_SWITCHED_OFF = frozenset(
    {
        Cia402State.SWITCH_ON_DISABLED,
        Cia402State.READY_TO_SWITCH_ON,
        Cia402State.FAULT,
        Cia402State.NOT_READY_TO_SWITCH_ON,
    }
)


@dataclass(frozen=True, slots=True)
class CommandStatistics:
    """Counters of the drive commands, for the console and /metrics."""

    commands: int
    accepted: int
    rejected: int
    audit_failures: int


class DriveCommandExecutor:
    """Carries out drive commands on the bus, checking each at execution time."""

    def __init__(
        self,
        supervisor: DriveSupervisor,
        clock: Clock,
        cell: Callable[[], CellView],
        record: Recorder,
        *,
        data_age_limit_ms: int,
        step_timeout_s: float = DEFAULT_STEP_TIMEOUT_S,
    ) -> None:
        self._supervisor = supervisor
        self._clock = clock
        self._cell = cell
        self._record = record
        self._checks = DriveFrameChecks(data_age_limit_ms)
        self._step_timeout_s = step_timeout_s
        self._busy: set[str] = set()
        # Bumped by every disable: an enable walk in flight stops at its next step.
        self._disable_generation: dict[str, int] = {}
        self._commands = self._accepted = self._rejected = self._audit_failures = 0

    def statistics(self) -> CommandStatistics:
        """Counters for the console and /metrics."""
        return CommandStatistics(
            self._commands, self._accepted, self._rejected, self._audit_failures
        )

    async def execute(self, action: DriveAction, frame: CommandFrame, name: str) -> CommandResult:
        """Check the frame, the cell and the drive now; record; then carry the command out."""
        self._commands += 1
        tracker = self._supervisor.tracker(name)
        cell = self._cell()
        now_ns = self._clock.monotonic_ns()
        if tracker is None:
            unknown = Verdict(CommandOutcome.INVALID, f"No drive is called {name!r}.")
            return await self._finish(action, frame, name, 0, unknown, {})
        if action is DriveAction.DISABLE:
            notes = self._checks.disable_notes(frame, cell, now_ns)
            return await self._disable(frame, tracker, notes)
        snapshot = tracker.snapshot(now_ns)
        verdict = (
            self._checks.check_frame(frame, now_ns)
            or self._checks.check_cell(action, frame, cell, now_ns)
            or self._checks.check_drive(action, snapshot, self._supervisor.bus.up, now_ns)
        )
        if verdict is None and name in self._busy:
            verdict = Verdict(
                CommandOutcome.REJECTED_NOT_READY,
                f"Another command on drive {name} is still in flight; nothing was sent.",
            )
        if verdict is not None:
            return await self._finish(action, frame, name, tracker.node_id, verdict, {})
        dispatched = await self._ledger(
            _entry(action, frame, tracker, "dispatched", "Passed the checks.", {})
        )
        if dispatched is None:
            self._rejected += 1
            return CommandResult(
                CommandOutcome.REJECTED_AUDIT_UNAVAILABLE,
                "Not executed: the audit ledger could not record the command.",
            )
        self._busy.add(name)
        try:
            if action is DriveAction.ENABLE:
                outcome = await self._enable(tracker)
            else:
                outcome = await self._fault_reset(tracker)
        finally:
            self._busy.discard(name)
        await self._supervisor.publish_now()
        return await self._finish(
            action, frame, name, tracker.node_id, outcome, {"dispatch_ledger_seq": dispatched}
        )

    # -- the walks -----------------------------------------------------------------------

    async def _enable(self, tracker: DriveTracker) -> Verdict:
        generation = self._disable_generation.get(tracker.name, 0)
        # At most one step per state, plus one: the walk cannot loop.
        for _ in range(len(_ENABLE_STEPS) + 1):
            state = tracker.snapshot(self._clock.monotonic_ns()).state
            if state is Cia402State.OPERATION_ENABLED:
                return Verdict(
                    CommandOutcome.ACCEPTED, f"Drive {tracker.name} is operation enabled."
                )
            if self._disable_generation.get(tracker.name, 0) != generation:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {tracker.name} was disabled while it was being enabled.",
                )
            step = _ENABLE_STEPS.get(state)
            if step is None:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {tracker.name} is {state.value}; the enable stopped there.",
                )
            controlword, target = step
            failed = await self._step(tracker, controlword, target)
            if failed is not None:
                return failed
        return Verdict(
            CommandOutcome.ACK_TIMEOUT,
            f"Drive {tracker.name} did not reach operation enabled.",
        )

    async def _disable(
        self, frame: CommandFrame, tracker: DriveTracker, notes: dict[str, object]
    ) -> CommandResult:
        self._disable_generation[tracker.name] = self._disable_generation.get(tracker.name, 0) + 1
        dispatched = await self._ledger(
            _entry(DriveAction.DISABLE, frame, tracker, "dispatched", "Switching off.", notes)
        )
        if dispatched is None:
            _log.warning("drive %s: disable not recorded; switching off anyway", tracker.name)
        state = tracker.snapshot(self._clock.monotonic_ns()).state
        if state in _SWITCHED_OFF or not self._supervisor.bus.up:
            verdict = (
                Verdict(CommandOutcome.ACCEPTED, f"Drive {tracker.name} is already {state.value}.")
                if self._supervisor.bus.up
                else Verdict(CommandOutcome.LINK_DOWN, "The CAN bus is down; nothing was sent.")
            )
        else:
            # Quick stop active leaves only by disable voltage; elsewhere shutdown is enough.
            controlword = (
                CW_DISABLE_VOLTAGE if state is Cia402State.QUICK_STOP_ACTIVE else CW_SHUTDOWN
            )
            verdict = await self._step(tracker, controlword, None) or Verdict(
                CommandOutcome.ACCEPTED, f"Drive {tracker.name} is switched off."
            )
        extra = dict(notes)
        if dispatched is not None:
            extra["dispatch_ledger_seq"] = dispatched
        await self._supervisor.publish_now()
        return await self._finish(
            DriveAction.DISABLE, frame, tracker.name, tracker.node_id, verdict, extra
        )

    async def _fault_reset(self, tracker: DriveTracker) -> Verdict:
        said: list[str] = []
        if tracker.snapshot(self._clock.monotonic_ns()).faulted:
            # Bit 7's rising edge resets the fault; from 0 so the edge is one.
            failed = await self._write(tracker, CW_DISABLE_VOLTAGE)
            failed = failed or await self._step(
                tracker, CW_FAULT_RESET, Cia402State.SWITCH_ON_DISABLED
            )
            if failed is not None:
                return failed
            said.append("fault reset, switch on disabled")
        if tracker.heartbeat_lost:
            if not tracker.clear_heartbeat_lost(self._clock.monotonic_ns()):
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {tracker.name}'s heartbeat is still missing.",
                )
            said.append("heartbeat loss cleared")
        if tracker.nmt is not NmtState.OPERATIONAL:
            try:
                await self._supervisor.nmt_start(tracker)
            except (BusDown, TimeoutError, OSError) as err:
                return Verdict(CommandOutcome.LINK_DOWN, f"NMT start failed: {err}.")
            said.append("NMT start sent")
        return Verdict(CommandOutcome.ACCEPTED, f"Drive {tracker.name}: {', '.join(said)}.")

    async def _step(
        self, tracker: DriveTracker, controlword: int, target: Cia402State | None
    ) -> Verdict | None:
        """Write the controlword and wait for `target` (None: for any switched-off state)."""
        failed = await self._write(tracker, controlword)
        if failed is not None:
            return failed
        deadline_ns = self._clock.monotonic_ns() + round(self._step_timeout_s * 1e9)
        while True:
            state = tracker.snapshot(self._clock.monotonic_ns()).state
            if state is target or (target is None and state in _SWITCHED_OFF):
                return None
            left_s = (deadline_ns - self._clock.monotonic_ns()) / 1e9
            if left_s <= 0:
                wanted = target.value if target else "switched off"
                return Verdict(
                    CommandOutcome.ACK_TIMEOUT,
                    f"Drive {tracker.name} did not reach {wanted} within "
                    f"{self._step_timeout_s:g} s after controlword 0x{controlword:04X} (it is "
                    f"{state.value}).",
                )
            await self._supervisor.wait_statusword(min(left_s, STATUSWORD_READ_AFTER_S))
            if tracker.snapshot(self._clock.monotonic_ns()).state is not target:
                # The deadline decides; a missed read is only a missed look.
                with contextlib.suppress(SdoNoAnswer, SdoRefused, BusDown, TimeoutError):
                    await self._supervisor.read_statusword(tracker)

    async def _write(self, tracker: DriveTracker, controlword: int) -> Verdict | None:
        try:
            await self._supervisor.bus.download(
                tracker.node_id, CONTROLWORD.index, 0, struct.pack("<H", controlword)
            )
        except SdoRefused as err:
            return Verdict(
                CommandOutcome.REJECTED_NOT_READY,
                f"Drive {tracker.name} refused controlword 0x{controlword:04X} "
                f"(SDO abort 0x{err.abort_code:08X}).",
            )
        except SdoNoAnswer:
            return Verdict(
                CommandOutcome.ACK_TIMEOUT,
                f"Drive {tracker.name} did not answer the controlword 0x{controlword:04X} write.",
            )
        except (BusDown, OSError) as err:
            return Verdict(CommandOutcome.LINK_DOWN, f"The CAN bus is down ({err}).")
        return None

    # -- the ledger ----------------------------------------------------------------------

    async def _finish(
        self,
        action: DriveAction,
        frame: CommandFrame,
        name: str,
        node_id: int,
        verdict: Verdict,
        extra: dict[str, object],
    ) -> CommandResult:
        parameters = dict(extra)
        entry = _entry_for(
            action, frame, name, node_id, verdict.outcome.value, verdict.detail, parameters
        )
        ledger_seq = await self._ledger(entry)
        if verdict.outcome is CommandOutcome.ACCEPTED:
            self._accepted += 1
        else:
            self._rejected += 1
        detail = verdict.detail
        if ledger_seq is None:
            detail += " The audit record of this outcome failed."
        return CommandResult(verdict.outcome, detail, ledger_seq=ledger_seq or 0)

    async def _ledger(self, entry: AuditEntryDraft) -> int | None:
        if not entry.cell_mode:
            entry = dataclasses.replace(entry, cell_mode=self._cell().safety.mode.value)
        try:
            return int(await self._record(entry))
        except Exception as err:
            self._audit_failures += 1
            _log.error("audit record of %s (%s) failed: %r", entry.action, entry.result, err)
            return None


def _entry(
    action: DriveAction,
    frame: CommandFrame,
    tracker: DriveTracker,
    result: str,
    detail: str,
    extra: dict[str, object],
) -> AuditEntryDraft:
    return _entry_for(action, frame, tracker.name, tracker.node_id, result, detail, dict(extra))


def _entry_for(
    action: DriveAction,
    frame: CommandFrame,
    name: str,
    node_id: int,
    result: str,
    detail: str,
    parameters: dict[str, object],
) -> AuditEntryDraft:
    parameters.update(
        {
            "drive": name,
            "node": node_id,
            "detail": detail,
            "frame_seq": frame.seq,
            "source_service": frame.source.service,
            "expected_mode": frame.mode.value,
            "issued_ns": frame.issued_ns,
            "deadline_ns": frame.deadline_ns,
        }
    )
    if frame.source.terminal:
        parameters["terminal"] = frame.source.terminal
    return AuditEntryDraft(
        action=f"drive.{action.value}",
        result=result,
        person=frame.source.person,
        parameters=parameters,
        safety_revision=frame.safety_revision,
        approval_id=frame.approval_id,
    )
