"""The drive capabilities as typed facades: DriveStatus (read) and DriveCommand (approval only).

Servers adapt a Feed of boards and a command handler to the capabilities; clients return the
value types of `cell._drivetypes`. The wire conversions for drives live here, beside them.
"""

from __future__ import annotations

from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._caps import FeedSubscription, SubscriptionServer, TaskSpawner, push_feed
from cell._drivetypes import (
    Cia402State,
    DriveAction,
    DriveBoard,
    DriveEmcy,
    DriveSnapshot,
    NmtState,
)
from cell._errors import rpc_call
from cell._feed import Feed
from cell._types import CommandFrame, CommandResult

_U32_MAX = 0xFFFFFFFF


def drive_to_wire(drive: DriveSnapshot, msg: Any) -> None:
    """Fill a DriveSnapshot message."""
    msg.name = drive.name
    msg.nodeId = drive.node_id & 0xFF
    msg.present = drive.present
    msg.nmtState = drive.nmt.value
    msg.cia402State = drive.state.value
    msg.statusword = drive.statusword & 0xFFFF
    msg.heartbeatFresh = drive.heartbeat_fresh
    msg.ageMs = max(0, min(drive.heartbeat_age_ms, _U32_MAX))
    msg.heartbeatLost = drive.heartbeat_lost
    msg.detail = drive.detail
    emcy = drive.last_emcy
    if emcy is not None:
        msg.emcyCode = emcy.code & 0xFFFF
        msg.emcyErrorRegister = emcy.error_register & 0xFF
        msg.emcyText = emcy.text
        msg.emcyAtNs = emcy.at_ns
        msg.emcyActive = emcy.active


def _known(enum_type: type[NmtState] | type[Cia402State], text: str) -> Any:
    try:
        return enum_type(text)
    except ValueError:
        return enum_type("unknown")


def drive_from_wire(msg: Any) -> DriveSnapshot:
    """Read a DriveSnapshot message; an unknown state name reads as unknown (not healthy)."""
    emcy = None
    if int(msg.emcyCode) or int(msg.emcyAtNs):
        emcy = DriveEmcy(
            code=int(msg.emcyCode),
            error_register=int(msg.emcyErrorRegister),
            text=str(msg.emcyText),
            at_ns=int(msg.emcyAtNs),
            active=bool(msg.emcyActive),
        )
    return DriveSnapshot(
        name=str(msg.name),
        node_id=int(msg.nodeId),
        present=bool(msg.present),
        nmt=_known(NmtState, str(msg.nmtState)),
        state=_known(Cia402State, str(msg.cia402State)),
        statusword=int(msg.statusword),
        heartbeat_fresh=bool(msg.heartbeatFresh),
        heartbeat_age_ms=int(msg.ageMs),
        heartbeat_lost=bool(msg.heartbeatLost),
        last_emcy=emcy,
        detail=str(msg.detail),
    )


def board_to_wire(board: DriveBoard) -> Any:
    """Build a DriveBoard message."""
    msg = schema.drives.DriveBoard.new_message()
    msg.revision = board.revision
    msg.busUp = board.bus_up
    msg.source = board.source
    msg.checkedAtMonoNs = board.checked_at_mono_ns
    msg.detail = board.detail
    drives = msg.init("drives", len(board.drives))
    for index, drive in enumerate(board.drives):
        drive_to_wire(drive, drives[index])
    return msg


def board_from_wire(msg: Any) -> DriveBoard:
    """Read a DriveBoard message."""
    return DriveBoard(
        revision=int(msg.revision),
        drives=tuple(drive_from_wire(d) for d in msg.drives),
        bus_up=bool(msg.busUp),
        source=str(msg.source),
        checked_at_mono_ns=int(msg.checkedAtMonoNs),
        detail=str(msg.detail),
    )


class DriveStatusServer(schema.drives.DriveStatus.Server):  # type: ignore[misc]
    """Serves a Feed of drive boards as the read-only DriveStatus capability.

    The gateway publishes on every change and every DRIVE_PUSH_PERIOD_S (same revision, newer
    check time), so a subscriber that hears nothing knows the stream is lost."""

    def __init__(self, feed: Feed[DriveBoard], tasks: TaskSpawner) -> None:
        self._feed = feed
        self._tasks = tasks

    async def current(self, _context: Any, **_: Any) -> None:
        """The latest board."""
        _context.results.board = board_to_wire(self._feed.latest)

    async def subscribe(self, sink: Any, _context: Any, **_: Any) -> None:
        """Push every board the gateway publishes until cancelled."""

        async def push(board: DriveBoard) -> None:
            await sink.push(board_to_wire(board))

        task = self._tasks.create_task(push_feed(self._feed, push))
        _context.results.subscription = SubscriptionServer(task)


class DriveReceiver(Protocol):
    """Where pushed boards go: a consumer's aging mirror (`cell._drivemirror`) or a Feed."""

    async def accept(self, board: DriveBoard) -> None:
        """Take one pushed board."""
        ...


class _FeedReceiver:
    """A plain Feed as a receiver: changes are published, re-confirmations only refresh it."""

    def __init__(self, feed: Feed[DriveBoard]) -> None:
        self._feed = feed

    async def accept(self, board: DriveBoard) -> None:
        latest = self._feed.latest
        if board.revision == latest.revision and board.revision != 0:
            self._feed.refresh(board)
        elif board.revision > latest.revision or board.revision == 0:
            await self._feed.publish(board)


class _DriveSink(schema.drives.DriveSink.Server):  # type: ignore[misc]
    def __init__(self, receiver: DriveReceiver) -> None:
        self._receiver = receiver

    async def push(self, board: Any, **_: Any) -> None:
        await self._receiver.accept(board_from_wire(board))


class DriveStatusClient:
    """The read-only drive state, as seen through a capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def current(self) -> DriveBoard:
        """The latest board."""
        response = await self._cap.current()
        return board_from_wire(response.board)

    @rpc_call
    async def mirror_into(self, target: Feed[DriveBoard] | DriveReceiver) -> FeedSubscription:
        """Subscribe; every pushed board goes to `target` (a Feed gets each change)."""
        receiver = _FeedReceiver(target) if isinstance(target, Feed) else target
        sink = _DriveSink(receiver)
        response = await self._cap.subscribe(sink)
        return FeedSubscription(response.subscription, sink)


class DriveCommandHandler(Protocol):
    """What a DriveCommand server delegates to (the CANopen gateway's command executor)."""

    async def execute(self, action: DriveAction, frame: CommandFrame, name: str) -> CommandResult:
        """Check the frame and the drive, and carry out one drive command."""
        ...


class DriveCommandServer(schema.drives.DriveCommand.Server):  # type: ignore[misc]
    """Serves a DriveCommandHandler as the DriveCommand capability."""

    def __init__(self, handler: DriveCommandHandler) -> None:
        self._handler = handler

    async def _run(self, action: DriveAction, frame: Any, name: str, context: Any) -> None:
        result = await self._handler.execute(action, wire.frame_from_wire(frame), str(name))
        wire.result_to_wire(result, context.results.init("result"))

    async def enable(self, frame: Any, name: str, _context: Any, **_: Any) -> None:
        """Walk the drive to Operation enabled."""
        await self._run(DriveAction.ENABLE, frame, name, _context)

    async def disable(self, frame: Any, name: str, _context: Any, **_: Any) -> None:
        """Switch the drive off (never refused for the frame's age)."""
        await self._run(DriveAction.DISABLE, frame, name, _context)

    async def faultReset(self, frame: Any, name: str, _context: Any, **_: Any) -> None:
        """Reset a 402 fault and re-admit a drive whose heartbeat was lost."""
        await self._run(DriveAction.FAULT_RESET, frame, name, _context)


_DRIVE_METHODS = {
    DriveAction.ENABLE: "enable",
    DriveAction.DISABLE: "disable",
    DriveAction.FAULT_RESET: "faultReset",
}


class DriveCommandClient:
    """Drive commands through a DriveCommand capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def execute(self, action: DriveAction, frame: CommandFrame, name: str) -> CommandResult:
        """Send one drive command; the gateway checks the frame and answers with the outcome."""
        request = self._cap._request(_DRIVE_METHODS[action])
        wire.frame_to_wire(frame, request.frame)
        request.name = name
        response = await request.send()
        return wire.result_from_wire(response.result)
