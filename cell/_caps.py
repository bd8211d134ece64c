"""Typed facades over the Cap'n Proto capabilities: frozen values in, frozen values out.

Servers adapt plain Python objects (a Feed, a command handler) to a capability; clients wrap a
capability and return value types. Nothing outside this module and `_wire` touches a capnp
builder or reader.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._binding import HolderBinding, Recorder, minter_server
from cell._errors import rpc_call
from cell._feed import Feed
from cell._types import (
    Actor,
    AuditEntryDraft,
    CellStatus,
    CommandFrame,
    CommandKind,
    CommandResult,
    SafetySnapshot,
)

log = logging.getLogger(__name__)


class TaskSpawner(Protocol):
    """Anything that starts tasks it owns (a TaskGroup, a service's task set)."""

    def create_task(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        """Start a task."""
        ...


class SubscriptionServer(schema.common.Subscription.Server):  # type: ignore[misc]
    """A handle on one push task; cancel or drop ends it."""

    def __init__(self, task: asyncio.Task[None]) -> None:
        self._task = task

    async def cancel(self, **_: Any) -> None:
        """End the pushes."""
        self._task.cancel()


async def push_feed(feed: Feed[Any], push: Callable[[Any], Awaitable[None]]) -> None:
    """Push every value of `feed` through `push` until cancelled or the subscriber is gone."""
    try:
        async for value in feed.follow():
            await push(value)
    except asyncio.CancelledError:
        raise
    except Exception as err:
        # A dead or revoked subscriber ends its own subscription. The subscriber notices the
        # silence (safety pushes come every poll) and subscribes again; said here once.
        text = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        log.warning("a subscription ended: its push failed (%s)", text)


class SafetyStateServer(schema.safety.SafetyState.Server):  # type: ignore[misc]
    """Serves a Feed of safety snapshots as the read-only SafetyState capability."""

    def __init__(self, feed: Feed[SafetySnapshot], tasks: TaskSpawner) -> None:
        self._feed = feed
        self._tasks = tasks

    async def current(self, _context: Any, **_: Any) -> None:
        """The latest snapshot."""
        _context.results.snapshot = wire.safety_to_wire(self._feed.latest)

    async def subscribe(self, sink: Any, _context: Any, **_: Any) -> None:
        """Push every snapshot the gateway publishes (after each poll) until cancelled."""

        async def push(snapshot: SafetySnapshot) -> None:
            await sink.push(wire.safety_to_wire(snapshot))

        task = self._tasks.create_task(push_feed(self._feed, push))
        _context.results.subscription = SubscriptionServer(task)


class CellStatusServer(schema.cell.CellStatus.Server):  # type: ignore[misc]
    """Serves a Feed of cell status as the read-only CellStatus capability."""

    def __init__(self, feed: Feed[CellStatus], tasks: TaskSpawner) -> None:
        self._feed = feed
        self._tasks = tasks

    async def current(self, _context: Any, **_: Any) -> None:
        """The latest status."""
        _context.results.status = wire.status_to_wire(self._feed.latest)

    async def subscribe(self, sink: Any, _context: Any, **_: Any) -> None:
        """Push every change to the sink until cancelled."""

        async def push(status: CellStatus) -> None:
            await sink.push(wire.status_to_wire(status))

        task = self._tasks.create_task(push_feed(self._feed, push))
        _context.results.subscription = SubscriptionServer(task)


class CommandHandler(Protocol):
    """What a CellCommand server delegates to (the PLC gateway's command executor)."""

    async def execute(
        self, kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        """Check the frame and carry out one command."""
        ...

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """A normal cycle stop that never waits for approval."""
        ...


class CellCommandServer(schema.cell.CellCommand.Server):  # type: ignore[misc]
    """Serves a CommandHandler as the CellCommand capability."""

    def __init__(self, handler: CommandHandler) -> None:
        self._handler = handler

    async def _run(
        self, kind: CommandKind, frame: Any, context: Any, program: int | None = None
    ) -> None:
        result = await self._handler.execute(kind, wire.frame_from_wire(frame), program)
        wire.result_to_wire(result, context.results.init("result"))

    async def selectProgram(self, frame: Any, program: int, _context: Any, **_: Any) -> None:
        """Select a program with the PLC handshake."""
        await self._run(CommandKind.SELECT_PROGRAM, frame, _context, int(program))

    async def start(self, frame: Any, _context: Any, **_: Any) -> None:
        """Start the selected program."""
        await self._run(CommandKind.START, frame, _context)

    async def hold(self, frame: Any, _context: Any, **_: Any) -> None:
        """Hold the running program."""
        await self._run(CommandKind.HOLD, frame, _context)

    async def resume(self, frame: Any, _context: Any, **_: Any) -> None:
        """Resume a held program."""
        await self._run(CommandKind.RESUME, frame, _context)

    async def stop(self, frame: Any, _context: Any, **_: Any) -> None:
        """Stop the cycle."""
        await self._run(CommandKind.STOP, frame, _context)

    async def home(self, frame: Any, _context: Any, **_: Any) -> None:
        """Move to home."""
        await self._run(CommandKind.HOME, frame, _context)

    async def faultReset(self, frame: Any, _context: Any, **_: Any) -> None:
        """Reset a robot fault (never a safety reset)."""
        await self._run(CommandKind.FAULT_RESET, frame, _context)


class StopServer(schema.cell.Stop.Server):  # type: ignore[misc]
    """Serves the stop-only attenuation of a CommandHandler to one holder (`binding`).

    A stop is never refused, not even for a forged actor: stopping is always safe, and a holder
    could stop under its own name anyway. It is carried out under the holder's name, and the
    forgery goes to the ledger."""

    def __init__(self, handler: CommandHandler, binding: HolderBinding) -> None:
        self._handler = handler
        self._binding = binding

    async def stop(self, source: Any, reason: str, _context: Any, **_: Any) -> None:
        """A normal cycle stop."""
        actor = await self._binding.correct(wire.actor_from_wire(source), "stop")
        result = await self._handler.stop(actor, str(reason))
        wire.result_to_wire(result, _context.results.init("result"))


def stop_minter(handler: CommandHandler, record: Recorder) -> Any:
    """The StopMinter the PLC gateway exports: one Stop bound to each holder."""
    return minter_server(
        schema.cell.StopMinter,
        lambda holder: StopServer(handler, HolderBinding("stop", holder, record)),
    )


class FeedSubscription:
    """A live subscription that mirrors a remote feed into a local Feed; `cancel` ends it."""

    def __init__(self, handle: Any, sink: Any) -> None:
        self._handle = handle
        self._sink = sink  # kept so the sink server lives as long as the subscription

    async def cancel(self) -> None:
        """End the subscription; safe to call twice and on a dead service."""
        handle, self._handle = self._handle, None
        if handle is not None:
            try:
                await handle.cancel()
            except Exception as err:  # the far end may already be gone
                log.debug("cancel of a dead subscription: %s", str(err).splitlines()[0][:200])


class SafetyReceiver(Protocol):
    """Where pushed safety snapshots go: a consumer's aging mirror (`cell._mirror`)."""

    async def accept(self, snapshot: SafetySnapshot) -> None:
        """Take one pushed snapshot."""
        ...


class _FeedReceiver:
    """A plain Feed as a receiver: changes are published, re-confirmations only refresh it."""

    def __init__(self, feed: Feed[SafetySnapshot]) -> None:
        self._feed = feed

    async def accept(self, snapshot: SafetySnapshot) -> None:
        latest = self._feed.latest
        if snapshot.revision == latest.revision and snapshot.revision != 0:
            self._feed.refresh(snapshot)
        # Pushes can overtake each other across hops; never let an older revision win.
        elif snapshot.revision > latest.revision or snapshot.revision == 0:
            await self._feed.publish(snapshot)


class _SafetySink(schema.safety.SafetySink.Server):  # type: ignore[misc]
    def __init__(self, receiver: SafetyReceiver) -> None:
        self._receiver = receiver

    async def push(self, snapshot: Any, **_: Any) -> None:
        await self._receiver.accept(wire.safety_from_wire(snapshot))


class _StatusSink(schema.cell.CellStatusSink.Server):  # type: ignore[misc]
    def __init__(self, feed: Feed[CellStatus]) -> None:
        self._feed = feed

    async def push(self, status: Any, **_: Any) -> None:
        value = wire.status_from_wire(status)
        if value.revision >= self._feed.latest.revision or value.revision == 0:
            await self._feed.publish(value)


class SafetyStateClient:
    """The read-only safety state, as seen through a capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def current(self) -> SafetySnapshot:
        """The latest snapshot."""
        response = await self._cap.current()
        return wire.safety_from_wire(response.snapshot)

    @rpc_call
    async def mirror_into(self, target: Feed[SafetySnapshot] | SafetyReceiver) -> FeedSubscription:
        """Subscribe; every pushed snapshot goes to `target` (a Feed gets each change)."""
        receiver = _FeedReceiver(target) if isinstance(target, Feed) else target
        sink = _SafetySink(receiver)
        response = await self._cap.subscribe(sink)
        return FeedSubscription(response.subscription, sink)


class CellStatusClient:
    """The read-only cell status, as seen through a capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def current(self) -> CellStatus:
        """The latest status."""
        response = await self._cap.current()
        return wire.status_from_wire(response.status)

    @rpc_call
    async def mirror_into(self, feed: Feed[CellStatus]) -> FeedSubscription:
        """Subscribe and publish every pushed status into `feed`."""
        sink = _StatusSink(feed)
        response = await self._cap.subscribe(sink)
        return FeedSubscription(response.subscription, sink)


_COMMAND_METHODS = {
    CommandKind.SELECT_PROGRAM: "selectProgram",
    CommandKind.START: "start",
    CommandKind.HOLD: "hold",
    CommandKind.RESUME: "resume",
    CommandKind.STOP: "stop",
    CommandKind.HOME: "home",
    CommandKind.FAULT_RESET: "faultReset",
}


class CellCommandClient:
    """Commands to the cell through a CellCommand capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def execute(
        self, kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        """Send one command; the gateway checks the frame and answers with the outcome."""
        request = self._cap._request(_COMMAND_METHODS[kind])
        wire.frame_to_wire(frame, request.frame)
        if kind is CommandKind.SELECT_PROGRAM:
            if program is None:
                raise ValueError("select_program needs a program number")
            request.program = program
        response = await request.send()
        return wire.result_from_wire(response.result)


class StopClient:
    """The stop-only capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Ask for a normal cycle stop."""
        request = self._cap.stop_request()
        wire.actor_to_wire(actor, request.source)
        request.reason = reason
        response = await request.send()
        return wire.result_from_wire(response.result)


class AuditWriterClient:
    """Appends to the audit ledger under the service name baked into the capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def append(self, draft: AuditEntryDraft) -> int:
        """Append one entry; returns its sequence number once it is durable."""
        request = self._cap.append_request()
        entry = request.entry
        entry.action = draft.action
        entry.person = draft.person
        entry.parametersJson = json.dumps(draft.parameters, sort_keys=True, default=str)
        entry.result = draft.result
        entry.cellMode = draft.cell_mode
        entry.safetyRevision = max(0, draft.safety_revision)
        entry.approvalId = draft.approval_id
        response = await request.send()
        return int(response.seq)
