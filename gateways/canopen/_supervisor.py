"""The drive supervisor: the bus, one tracker per drive, and the board they make.

`DriveSupervisor` is an async context manager owning a TaskGroup: the bus connection
(`_bus.CanBus`), one boot loop per drive (identify by SDO, NMT start; a drive that does not
answer is missing and retried with back-off, logged once), and the board loop (judge every
heartbeat against the consumer timeout, publish the board on every change and re-publish it
every DRIVE_PUSH_PERIOD_S with its check time moved on). Frames come in on the event loop from
the bus's notifier thread; nothing here blocks on the bus.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, replace
from typing import Any

from cell import DRIVE_PUSH_PERIOD_S, Clock, DriveBoard, DriveSnapshot, NmtState
from gateways.canopen._bus import NMT_START, BusConfig, BusDown, CanBus, SdoNoAnswer, SdoRefused
from gateways.canopen._emcy import emcy_text
from gateways.canopen._frames import (
    BadFrame,
    Emergency,
    Frame,
    Heartbeat,
    MalformedCount,
    MalformedLog,
    Statusword,
    Unused,
)
from gateways.canopen._nodes import DriveTracker
from gateways.canopen._objects import read_identity, read_statusword, statusword_mapped_first

_log = logging.getLogger(__name__)

BOOT_RETRY_FIRST_S = 1.0
BOOT_RETRY_MAX_S = 10.0
# How long `start` waits for the first boot round of every drive before it returns.
FIRST_ROUND_BOUND_S = 2.0
# A drive whose TPDO1 does not carry the statusword is read by SDO this often.
STATUSWORD_POLL_S = 0.1
# After an NMT start, the next one waits this long for the heartbeat to say operational.
NMT_START_SPACING_S = 0.5
FIRST_HEARTBEAT_POLL_S = 0.01
# How long a heartbeat loss waits for frames this process may not have read yet.
LOSS_CONFIRM_S = 0.02
CONTROLWORD = 0x6040
CW_DISABLE_VOLTAGE = 0x0000

BoardSink = Callable[[DriveBoard], Awaitable[None]]


@dataclass(frozen=True, slots=True)
class BusStatistics:
    """Counters of the bus and its frames, for the console and /metrics."""

    bus_up: bool
    connects: int
    outages: int
    heartbeats: int
    emcys: int
    statuswords: int
    unused: int
    malformed: tuple[MalformedCount, ...]
    malformed_total: int
    sdo_calls: int
    sdo_failures: int
    nmt_starts: int
    board_revision: int
    tap_failures: int


class DriveSupervisor:
    """Supervises the configured CiA 402 drives on one CAN bus and publishes their board."""

    def __init__(
        self,
        config: BusConfig,
        clock: Clock,
        nodes: tuple[tuple[str, int], ...],
        *,
        heartbeat_timeout_ms: int,
        sdo_timeout_s: float,
        on_board: BoardSink,
        push_period_s: float = DRIVE_PUSH_PERIOD_S,
    ) -> None:
        self._clock = clock
        self._on_board = on_board
        self._push_period_ns = round(push_period_s * 1e9)
        self._trackers = {
            name: DriveTracker(name, node, heartbeat_timeout_ms) for name, node in nodes
        }
        self._by_node = {t.node_id: t for t in self._trackers.values()}
        self.bus = CanBus(
            config,
            clock,
            self._by_node,
            sdo_timeout_s=sdo_timeout_s,
            on_frame=self._frame,
            on_state=self._bus_state,
        )
        self.source = config.address
        self._bus_detail = "not connected yet"
        self._malformed = MalformedLog(clock)
        self._changed = asyncio.Event()
        # Set (and replaced) on every statusword: what a 402 walk waits on.
        self._statusword_seen = asyncio.Event()
        self._boot_wake = {name: asyncio.Event() for name in self._trackers}
        self._first_round = {name: asyncio.Event() for name in self._trackers}
        self._bus_tried = asyncio.Event()
        self._nmt_started_at: dict[str, int] = {}
        self._poll_statusword: set[str] = set()
        self._board = DriveBoard.unknown(nodes, self.source, "the CAN bus is not connected yet")
        self._heartbeats = self._emcys = self._statuswords = self._unused = self._nmt_starts = 0
        self._group: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    # -- lifecycle -----------------------------------------------------------------------

    async def __aenter__(self) -> DriveSupervisor:
        group = asyncio.TaskGroup()
        await group.__aenter__()
        self._group = group
        self._spawn(self.bus.run(), "can-bus")
        self._spawn(self._board_forever(), "can-board")
        for tracker in self._trackers.values():
            self._spawn(self._boot_forever(tracker), f"can-boot-{tracker.name}")
        await self._first_boot_round()
        return self

    async def __aexit__(self, *exc: object) -> None:
        group, self._group = self._group, None
        if group is None:
            return
        for task in self._tasks:
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await group.__aexit__(None, None, None)

    async def _first_boot_round(self) -> None:
        """Wait (bounded) until every drive has had its first boot round, in parallel."""
        waits = [asyncio.ensure_future(e.wait()) for e in self._first_round.values()]
        try:
            await asyncio.wait(waits, timeout=FIRST_ROUND_BOUND_S)
        finally:
            for wait in waits:
                wait.cancel()
        await self._publish_if_changed(force=True)

    # -- what others read ----------------------------------------------------------------

    @property
    def board(self) -> DriveBoard:
        """The newest board published."""
        return self._board

    def tracker(self, name: str) -> DriveTracker | None:
        """The tracker of a configured drive; None for a name that is not configured."""
        return self._trackers.get(name)

    def snapshot(self, name: str) -> DriveSnapshot | None:
        """The drive as of now."""
        tracker = self._trackers.get(name)
        return None if tracker is None else tracker.snapshot(self._clock.monotonic_ns())

    def statistics(self) -> BusStatistics:
        """Counters for the console and /metrics."""
        bus = self.bus
        return BusStatistics(
            bus_up=bus.up,
            connects=bus.connects,
            outages=bus.outages,
            heartbeats=self._heartbeats,
            emcys=self._emcys,
            statuswords=self._statuswords,
            unused=self._unused,
            malformed=self._malformed.counts(),
            malformed_total=self._malformed.total,
            sdo_calls=bus.sdo_calls,
            sdo_failures=bus.sdo_failures,
            nmt_starts=self._nmt_starts,
            board_revision=self._board.revision,
            tap_failures=bus.tap_failures,
        )

    def changed(self) -> None:
        """Something a tracker holds changed: publish the board soon."""
        self._changed.set()

    async def publish_now(self) -> None:
        """Publish the board at once if it changed (a command's result and the board agree)."""
        await self._publish_if_changed()

    async def wait_statusword(self, timeout_s: float) -> None:
        """Wait for the next statusword of any drive (TPDO or SDO), at most `timeout_s`."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._statusword_seen.wait(), timeout_s)

    async def read_statusword(self, tracker: DriveTracker) -> int:
        """Read 0x6041 by SDO into the tracker."""
        statusword = await read_statusword(self.bus, tracker.node_id)
        tracker.status(statusword)
        self._statusword_news()
        self.changed()
        return statusword

    async def nmt_start(self, tracker: DriveTracker) -> None:
        """Send NMT start to the drive (the next one waits a little for its heartbeat)."""
        self._nmt_started_at[tracker.name] = self._clock.monotonic_ns()
        self._nmt_starts += 1
        await self.bus.nmt(NMT_START, tracker.node_id)

    # -- frames from the bus (on the event loop) -----------------------------------------

    def _frame(self, frame: Frame, at_ns: int) -> None:
        # Called by call_soon_threadsafe: an exception here would only be logged by asyncio,
        # but a frame must never stop the supervision, so everything is guarded.
        try:
            self._take(frame, at_ns)
        except Exception:
            _log.exception("CAN frame %r could not be taken", frame)

    def _take(self, frame: Frame, at_ns: int) -> None:
        if isinstance(frame, BadFrame):
            self._malformed.note(frame)
            return
        if isinstance(frame, Unused):
            self._unused += 1
            return
        tracker = self._by_node[frame.node_id]
        if isinstance(frame, Heartbeat):
            self._heartbeats += 1
            was = tracker.nmt
            needs_start = tracker.heartbeat(frame.state, at_ns)
            if tracker.nmt is not was:
                self.changed()
            if not tracker.present:
                self._boot_wake[tracker.name].set()
            elif needs_start and self._may_start(tracker, at_ns):
                if was is not NmtState.UNKNOWN:
                    _log.warning(
                        "drive %s (node %d) reports %s: starting it again",
                        tracker.name,
                        tracker.node_id,
                        tracker.nmt.value,
                    )
                self._spawn(self._start_quietly(tracker), f"can-nmt-{tracker.name}")
        elif isinstance(frame, Emergency):
            self._emcys += 1
            tracker.emergency(frame.code, frame.error_register, self._clock.wall_ns())
            _log.warning(
                "drive %s (node %d) EMCY 0x%04X %s, error register 0x%02X",
                tracker.name,
                tracker.node_id,
                frame.code,
                emcy_text(frame.code),
                frame.error_register,
                extra={"drive": tracker.name, "emcy_code": frame.code},
            )
            self.changed()
        elif isinstance(frame, Statusword):
            self._statuswords += 1
            if tracker.name in self._poll_statusword:
                return  # TPDO1 does not carry the statusword first on this drive
            if tracker.statusword != frame.statusword:
                tracker.status(frame.statusword)
                self.changed()
            self._statusword_news()

    def _may_start(self, tracker: DriveTracker, now_ns: int) -> bool:
        last = self._nmt_started_at.get(tracker.name)
        return last is None or now_ns - last >= NMT_START_SPACING_S * 1e9

    def _statusword_news(self) -> None:
        seen, self._statusword_seen = self._statusword_seen, asyncio.Event()
        seen.set()

    def _bus_state(self, up: bool, detail: str) -> None:
        self._bus_detail = detail
        if up:
            for wake in self._boot_wake.values():
                wake.set()  # the drives may have changed while the bus was away
        self._bus_tried.set()
        self.changed()

    def _spawn(self, work: Coroutine[Any, Any, None], name: str) -> None:
        group = self._group
        if group is None:
            work.close()
            return
        task = group.create_task(work, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _start_quietly(self, tracker: DriveTracker) -> None:
        with contextlib.suppress(BusDown, TimeoutError, OSError):
            await self.nmt_start(tracker)

    # -- boot rounds ---------------------------------------------------------------------

    async def _boot_forever(self, tracker: DriveTracker) -> None:
        delay_s = BOOT_RETRY_FIRST_S
        wake = self._boot_wake[tracker.name]
        missing_since: str | None = None
        while True:
            wake.clear()
            if not self.bus.up:
                if self._bus_tried.is_set():
                    tracker.missing(self._bus_detail or "the CAN bus is not connected")
                    self._first_round[tracker.name].set()
                await wake.wait()
                continue
            try:
                await self._boot(tracker)
            except (SdoNoAnswer, SdoRefused, BusDown, TimeoutError, OSError) as err:
                why = f"no answer to its boot round ({err})"
                tracker.missing(f"drive {tracker.name} (node {tracker.node_id}) is missing: {why}")
                if missing_since is None:
                    missing_since = why
                    _log.warning(
                        "drive %s (node %d) missing: %s; retrying with back-off up to %.0f s",
                        tracker.name,
                        tracker.node_id,
                        why,
                        BOOT_RETRY_MAX_S,
                        extra={"drive": tracker.name, "node": tracker.node_id},
                    )
                self.changed()
                self._first_round[tracker.name].set()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), delay_s)
                delay_s = min(delay_s * 2, BOOT_RETRY_MAX_S)
                continue
            # Heartbeats heard while it was still being identified asked for this very round.
            wake.clear()
            if missing_since is not None:
                _log.info("drive %s (node %d) answers again", tracker.name, tracker.node_id)
            missing_since = None
            delay_s = BOOT_RETRY_FIRST_S
            if not self._first_round[tracker.name].is_set():
                await self._first_heartbeat(tracker)
            self.changed()
            self._first_round[tracker.name].set()
            await wake.wait()  # the bus came back: identify the drive again

    async def _first_heartbeat(self, tracker: DriveTracker) -> None:
        """Give a just-started drive a few heartbeat periods to say operational, so the first
        board consumers see is a known one."""
        identity = tracker.identity
        period_s = (identity.heartbeat_producer_ms if identity else 0) / 1000 or 0.1
        deadline_ns = self._clock.monotonic_ns() + round(min(1.0, 3 * period_s) * 1e9)
        while tracker.nmt is not NmtState.OPERATIONAL and self._clock.monotonic_ns() < deadline_ns:
            await self._clock.sleep(FIRST_HEARTBEAT_POLL_S)

    async def _boot(self, tracker: DriveTracker) -> None:
        bus, node = self.bus, tracker.node_id
        identity = await read_identity(bus, node)
        mapped = await statusword_mapped_first(bus, node)
        statusword = await read_statusword(bus, node)
        if not mapped and tracker.name not in self._poll_statusword:
            self._poll_statusword.add(tracker.name)
            _log.warning(
                "drive %s (node %d): TPDO1 does not map the statusword first; reading it by SDO",
                tracker.name,
                node,
            )
            self._spawn(self._poll_statusword_forever(tracker), f"can-poll-{tracker.name}")
        first = tracker.identity is None
        tracker.identified(identity, statusword)
        if first:
            _log.info(
                "drive %s (node %d) identified: %s, heartbeat every %d ms",
                tracker.name,
                node,
                tracker.detail,
                identity.heartbeat_producer_ms,
                extra={"drive": tracker.name, "node": node},
            )
        if not identity.is_drive:
            _log.warning("drive %s (node %d): %s", tracker.name, node, tracker.detail)
        await self.nmt_start(tracker)

    async def _poll_statusword_forever(self, tracker: DriveTracker) -> None:
        while True:
            await self._clock.sleep(STATUSWORD_POLL_S)
            before = tracker.statusword
            with contextlib.suppress(SdoNoAnswer, SdoRefused, BusDown, TimeoutError, OSError):
                await self.read_statusword(tracker)
            if tracker.statusword != before:
                self.changed()

    # -- the board -----------------------------------------------------------------------

    async def _board_forever(self) -> None:
        while True:
            now_ns = self._clock.monotonic_ns()
            if any(self._going_stale(t, now_ns) for t in self._trackers.values()):
                # A stall of this process (the loop or the notifier thread held up) leaves
                # heartbeats unread in the socket: let them in before calling it a loss.
                await self._clock.sleep(LOSS_CONFIRM_S)
                now_ns = self._clock.monotonic_ns()
            for tracker in self._trackers.values():
                if tracker.check(now_ns):
                    self._heartbeat_lost(tracker, now_ns)
            await self._publish_if_changed()
            self._malformed.summarize()
            await self._wait_for_news(self._next_wake_s())

    @staticmethod
    def _going_stale(tracker: DriveTracker, now_ns: int) -> bool:
        heard = tracker.heartbeat_at_ns is not None
        return heard and not tracker.heartbeat_lost and not tracker.heartbeat_fresh(now_ns)

    def _next_wake_s(self) -> float:
        now_ns = self._clock.monotonic_ns()
        wake_ns = self._board.checked_at_mono_ns + self._push_period_ns
        for tracker in self._trackers.values():
            deadline = tracker.heartbeat_deadline_ns()
            if deadline is not None and not tracker.heartbeat_lost:
                wake_ns = min(wake_ns, deadline + 1_000_000)
        return max(0.001, (wake_ns - now_ns) / 1e9)

    async def _wait_for_news(self, timeout_s: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._changed.wait(), timeout_s)
        self._changed.clear()

    def _heartbeat_lost(self, tracker: DriveTracker, now_ns: int) -> None:
        age_ms = (now_ns - (tracker.heartbeat_at_ns or now_ns)) // 1_000_000
        _log.warning(
            "drive %s (node %d) heartbeat lost (none for %d ms); switching it off",
            tracker.name,
            tracker.node_id,
            age_ms,
            extra={"drive": tracker.name, "node": tracker.node_id},
        )
        self._spawn(self._switch_off_once(tracker), f"can-off-{tracker.name}")

    async def _switch_off_once(self, tracker: DriveTracker) -> None:
        """Disable voltage, once: switching off is always allowed, and a silent drive most
        likely does not hear it, so it is not repeated."""
        try:
            data = struct.pack("<H", CW_DISABLE_VOLTAGE)
            await self.bus.download(tracker.node_id, CONTROLWORD, 0, data)
        except (SdoNoAnswer, SdoRefused, BusDown, TimeoutError, OSError) as err:
            _log.warning(
                "drive %s: the switch-off after the heartbeat loss failed: %s", tracker.name, err
            )
        else:
            _log.info("drive %s switched off after its heartbeat loss", tracker.name)

    async def _publish_if_changed(self, force: bool = False) -> None:
        now_ns = self._clock.monotonic_ns()
        drives = tuple(t.snapshot(now_ns) for t in self._trackers.values())
        bus_up = self.bus.up
        detail = "" if bus_up else self._bus_detail
        board = self._board
        same = (
            bus_up == board.bus_up
            and detail == board.detail
            and _content(drives) == _content(board.drives)
        )
        if same and not force and now_ns - board.checked_at_mono_ns < self._push_period_ns:
            return
        revision = board.revision if same and board.revision else board.revision + 1
        self._board = DriveBoard(
            revision=revision,
            drives=drives,
            bus_up=bus_up,
            source=self.source,
            checked_at_mono_ns=now_ns,
            detail=detail,
        )
        await self._on_board(self._board)


def _content(drives: tuple[DriveSnapshot, ...]) -> tuple[DriveSnapshot, ...]:
    """The drives without what moves on its own (the heartbeat age): a change is news."""
    return tuple(replace(d, heartbeat_age_ms=0) for d in drives)
