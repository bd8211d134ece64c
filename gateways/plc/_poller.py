"""The PLC poller: reads the status block every cycle, derives safety and status, writes
SUP_HEARTBEAT, and tells its callbacks about every change (and only about changes)."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

from cell import CellStatus, Clock, SafetyReason, SafetySnapshot
from gateways.plc._errors import PlcError, PlcExceptionResponse, PlcImageError, PlcLinkError
from gateways.plc._lifecycle import TaskGroupOwner
from gateways.plc._link import PlcLink
from gateways.plc._registers import CMD_ACK_SEQ, SUP_HEARTBEAT, U16_MASK
from gateways.plc._safety import (
    DEFAULT_LIMITS,
    HeartbeatState,
    SafetyLimits,
    derive_cell_status,
    derive_safety,
    image_problems,
    observe_heartbeats,
)

_log = logging.getLogger(__name__)
_T = TypeVar("_T")

DEFAULT_POLL_PERIOD_S = 0.02
# The PLC drops COMM_WATCHDOG after 500 ms without a change; 100 ms leaves four writes of slack.
DEFAULT_SUP_HEARTBEAT_PERIOD_S = 0.1

SafetyCallback = Callable[[SafetySnapshot], Awaitable[None]]
StatusCallback = Callable[[CellStatus], Awaitable[None]]


@dataclass(frozen=True, slots=True)
class PlcView:
    """The newest derived state, as the command executor checks it at execution time."""

    safety: SafetySnapshot
    status: CellStatus
    # Revision of the last snapshot at which safety degraded (ok before, not ok now), 0 if none.
    degraded_at_revision: int
    # Monotonic time of the poll this view comes from (0 before the first poll).
    polled_at_ns: int
    # CMD_ACK_SEQ of the newest trusted image; None when none has been read.
    cmd_ack_seq: int | None = None
    # Why the last status read failed, "" when it worked.
    read_failure: str = ""
    # The Modbus exception code of that failure, 0 when it was not an exception response.
    read_exception_code: int = 0


@dataclass(frozen=True, slots=True)
class PollerStatistics:
    """Counters of the poller, for the console and /metrics."""

    polls: int
    failures: int
    last_poll_duration_ms: float
    link_up: bool
    reconnects: int
    safety_revision: int
    status_revision: int
    safety_publications: int
    safety_changes: int
    status_publications: int
    heartbeat_writes: int
    heartbeat_failures: int


class _FailureLog:
    """Logs a kind of failure once when it starts and once when it ends, never per attempt."""

    def __init__(self, clock: Clock, what: str) -> None:
        self._clock = clock
        self._what = what
        self._since_ns: int | None = None

    def failed(self, cause: str) -> None:
        if self._since_ns is None:
            self._since_ns = self._clock.monotonic_ns()
            _log.warning("%s failing: %s", self._what, cause)

    def worked(self) -> None:
        if self._since_ns is not None:
            duration_ms = (self._clock.monotonic_ns() - self._since_ns) // 1_000_000
            self._since_ns = None
            _log.info("%s working again after %d ms", self._what, duration_ms)


class PlcPoller(TaskGroupOwner):
    """An async context manager that polls the PLC and keeps SUP_HEARTBEAT moving.

    The safety callback hears every poll, in revision order (a newer check time on the same
    revision when nothing changed), the status callback every change and nothing else. A failed
    read publishes LINK_DOWN at once; a read that hangs past the data age limit publishes
    DATA_STALE before the link's own timeout strikes; a bug in derivation publishes DATA_STALE
    rather than leave the last snapshot standing.
    """

    def __init__(
        self,
        link: PlcLink,
        clock: Clock,
        *,
        source: str,
        on_safety: SafetyCallback,
        on_status: StatusCallback,
        poll_period_s: float = DEFAULT_POLL_PERIOD_S,
        sup_heartbeat_period_s: float = DEFAULT_SUP_HEARTBEAT_PERIOD_S,
        limits: SafetyLimits = DEFAULT_LIMITS,
    ) -> None:
        if poll_period_s <= 0 or sup_heartbeat_period_s <= 0:
            raise ValueError("poll and heartbeat periods must be positive")
        super().__init__()
        self._link = link
        self._clock = clock
        self._source = source
        self._on_safety = on_safety
        self._on_status = on_status
        self._poll_period_ns = round(poll_period_s * 1e9)
        self._sup_heartbeat_period_s = sup_heartbeat_period_s
        self._limits = limits
        self._heartbeats = HeartbeatState()
        self._view = PlcView(
            safety=SafetySnapshot.unknown(source),
            status=CellStatus.unknown(),
            degraded_at_revision=0,
            polled_at_ns=0,
            read_failure="not polled yet",
        )
        self._last_read_at_ns: int | None = None
        # The newest poll whose read failed or whose image was untrusted (LINK_UNSTEADY).
        self._untrusted_at_ns: int | None = None
        # When the status read in flight was sent; None while no read is in flight.
        self._reading_since_ns: int | None = None
        # Held while a new view is derived and published, so subscribers get revisions in order.
        self._publish_lock = asyncio.Lock()
        self._data_link_up = False
        self._link_since_ns = 0
        self._polls = 0
        self._failures = 0
        self._last_poll_duration_ns = 0
        self._safety_publications = 0
        self._safety_changes = 0
        self._last_safety_push_ns = 0
        self._pushes_paused = False
        self._status_publications = 0
        self._heartbeat_value = 0
        self._heartbeat_writes = 0
        self._heartbeat_failures = 0
        self._read_log = _FailureLog(clock, f"PLC status read from {source}")
        self._heartbeat_log = _FailureLog(clock, f"SUP_HEARTBEAT write to {source}")
        self._callback_log = _FailureLog(clock, "safety/status subscriber callback")
        self._internal_log = _FailureLog(clock, "PLC poll (internal error)")

    def view(self) -> PlcView:
        """The newest derived state."""
        return self._view

    @property
    def safety(self) -> SafetySnapshot:
        """The newest safety snapshot."""
        return self._view.safety

    @property
    def status(self) -> CellStatus:
        """The newest cell status."""
        return self._view.status

    def statistics(self) -> PollerStatistics:
        """Counters for the console and /metrics."""
        return PollerStatistics(
            polls=self._polls,
            failures=self._failures,
            last_poll_duration_ms=self._last_poll_duration_ns / 1e6,
            link_up=self._data_link_up,
            reconnects=self._link.reconnects,
            safety_revision=self._view.safety.revision,
            status_revision=self._view.status.revision,
            safety_publications=self._safety_publications,
            safety_changes=self._safety_changes,
            status_publications=self._status_publications,
            heartbeat_writes=self._heartbeat_writes,
            heartbeat_failures=self._heartbeat_failures,
        )

    async def _start(self) -> None:
        self._spawn(self._poll_forever(), name="plc-poll")
        self._spawn(self._heartbeat_forever(), name="plc-sup-heartbeat")
        self._spawn(self._watch_data_age_forever(), name="plc-data-age")

    def _closing(self) -> None:
        # Nothing to refuse: reads of the last view stay valid after close.
        pass

    async def _release(self) -> None:
        # Nothing to free: the link belongs to whoever handed it in.
        pass

    async def poll_once(self) -> None:
        """One poll: read, derive, publish safety (always) and status (on change)."""
        started_ns = self._clock.monotonic_ns()
        image: Sequence[int] | None = None
        failure = ""
        exception_code = 0
        refused = ""
        self._reading_since_ns = started_ns
        try:
            image = await self._link.read_status_block()
        except PlcExceptionResponse as err:
            failure, exception_code, refused = str(err), err.exception_code, err.refusal_text
            self._read_log.failed(failure)
        except PlcLinkError as err:
            # The link logs its own break and recovery; logging here too would say it twice.
            failure = str(err)
        except PlcImageError as err:
            # The PLC answered, with garbage: judge what it sent, which reads as corrupt.
            image = err.registers
            self._read_log.failed(str(err))
        except PlcError as err:
            failure = str(err)
            self._read_log.failed(failure)
        else:
            self._read_log.worked()
            self._last_read_at_ns = started_ns
        finally:
            self._reading_since_ns = None
        async with self._publish_lock:
            await self._judge(image, started_ns, failure, exception_code, refused)

    async def _judge(
        self,
        image: Sequence[int] | None,
        started_ns: int,
        failure: str,
        exception_code: int,
        refused: str,
    ) -> None:
        now_ns = self._clock.monotonic_ns()
        self._polls += 1
        self._last_poll_duration_ns = now_ns - started_ns
        if image is None or image_problems(image):
            self._untrusted_at_ns = now_ns
        if image is None:
            self._failures += 1
            # Counters seen before an outage prove nothing about the PLC after it.
            self._heartbeats = HeartbeatState()
        else:
            self._heartbeats = observe_heartbeats(self._heartbeats, image, now_ns)
        # A PLC that answers with an exception is reachable: the link is up, its data missing.
        data_link_up = image is not None or bool(refused)
        wall_ns = self._clock.wall_ns()
        if data_link_up != self._data_link_up or self._link_since_ns == 0:
            self._data_link_up = data_link_up
            self._link_since_ns = wall_ns
        previous = self._view
        safety = derive_safety(
            image,
            previous=previous.safety,
            heartbeats=self._heartbeats,
            now_ns=now_ns,
            wall_ns=wall_ns,
            read_at_ns=self._last_read_at_ns,
            link_up=data_link_up,
            source=self._source,
            limits=self._limits,
            refused=refused,
            untrusted_at_ns=self._untrusted_at_ns,
        )
        status = derive_cell_status(
            image,
            previous=previous.status,
            now_ns=now_ns,
            wall_ns=wall_ns,
            read_at_ns=self._last_read_at_ns,
            link_up=data_link_up,
            link_since_ns=self._link_since_ns,
            refused=refused,
        )
        if status.stop_undelivered and status.known and not status.moving:
            # The robot is seen stopped: the stop that could not be written is not needed now.
            revision = max(status.revision, previous.status.revision + 1)
            status = dataclasses.replace(status, stop_undelivered=False, revision=revision)
        self._view = PlcView(
            safety=safety,
            status=status,
            degraded_at_revision=_degraded_at(previous, safety),
            polled_at_ns=now_ns,
            read_failure=failure,
            read_exception_code=exception_code,
            # Kept through an outage: the stop path writes the next sequence number without
            # reading it first, and the last one seen is the best guess.
            cmd_ack_seq=(
                CMD_ACK_SEQ.value(image) if status.known and image else previous.cmd_ack_seq
            ),
        )
        # Safety goes out after every poll, changed or not: the newer check time is what tells
        # each consumer that the gateway still stands behind it (silence means unknown).
        if safety.revision != previous.safety.revision:
            self._safety_changes += 1
        await self._publish_safety(safety)
        if status.revision != previous.status.revision:
            self._status_publications += 1
            await self._publish(self._on_status, status)

    async def check_data_age(self) -> None:
        """While a status read hangs: vouch for the view every poll period, DATA_STALE once the
        data is older than the data age limit.

        A silent PLC otherwise keeps the last snapshot (perhaps ok) alive until the link
        timeout; this caps how long an ok can outlive its evidence at the age limit plus one
        poll period, and it keeps the pushes going, so consumers can tell a slow PLC (not safe,
        data stale) from a gateway that says nothing (safety unknown). Only a read in flight
        counts: after a stall of the gateway itself, the next poll judges fresh data instead.
        """
        reading_since_ns, last_read_ns = self._reading_since_ns, self._last_read_at_ns
        if reading_since_ns is None:
            return
        now_ns = self._clock.monotonic_ns()
        if now_ns - self._last_safety_push_ns < self._poll_period_ns:
            return
        age_ms = (now_ns - (last_read_ns or reading_since_ns)) // 1_000_000
        await self._publish_checked(age_ms, stale=last_read_ns is not None)

    async def _publish_checked(self, age_ms: int, *, stale: bool) -> None:
        """Re-send the current view's safety stamped now; DATA_STALE first when `stale` and the
        data is past the age limit."""
        async with self._publish_lock:
            now_ns = self._clock.monotonic_ns()
            previous = self._view
            safety = dataclasses.replace(
                previous.safety,
                age_ms=age_ms,
                taken_at_ns=self._clock.wall_ns(),
                checked_at_mono_ns=now_ns,
            )
            too_old = stale and age_ms > self._limits.data_age_limit_ms
            if (
                too_old
                and previous.safety.link_up
                and SafetyReason.DATA_STALE not in safety.reasons
            ):
                found = {*previous.safety.reasons, SafetyReason.DATA_STALE}
                safety = dataclasses.replace(
                    safety,
                    revision=previous.safety.revision + 1,
                    ok=False,
                    reasons=tuple(reason for reason in SafetyReason if reason in found),
                )
                self._safety_changes += 1
            self._view = dataclasses.replace(
                previous, safety=safety, degraded_at_revision=_degraded_at(previous, safety)
            )
            await self._publish_safety(safety)

    async def _publish_safety(self, safety: SafetySnapshot) -> None:
        self._last_safety_push_ns = safety.checked_at_mono_ns
        self._safety_publications += 1
        if not self._pushes_paused:
            await self._publish(self._on_safety, safety)

    async def note_stop_undelivered(self) -> None:
        """A stop could not be written: say so in the status until the robot is seen stopped."""
        async with self._publish_lock:
            previous = self._view
            if previous.status.stop_undelivered:
                return
            status = dataclasses.replace(
                previous.status, stop_undelivered=True, revision=previous.status.revision + 1
            )
            self._view = dataclasses.replace(previous, status=status)
            self._status_publications += 1
            await self._publish(self._on_status, status)

    def pause_pushes(self, paused: bool) -> None:
        """Test hook: stop (or restart) sending safety, while `view()` and `current()` go on.

        It exists so tests can show that every consumer notices a push stream that dies while
        its capability still answers; the service wires it to a signal only when asked to.
        """
        self._pushes_paused = paused

    async def _publish(self, callback: Callable[[_T], Awaitable[None]], value: _T) -> None:
        try:
            await callback(value)
        except Exception as err:
            # A broken subscriber must not stop the safety poll for everyone else.
            self._callback_log.failed(repr(err))
        else:
            self._callback_log.worked()

    # Each loop also stops on `_closed`: on Python 3.11 asyncio.wait_for (inside pymodbus and
    # asyncua) can swallow a cancellation that lands as its inner call completes, and a loop
    # that only waited to be cancelled then ran on and kept aclose() waiting for ever.
    async def _poll_forever(self) -> None:
        next_due_ns = self._clock.monotonic_ns()
        while not self._closed:
            try:
                await self.poll_once()
            except Exception as err:
                # A bug must not silently freeze the last (maybe ok) snapshot: say not ok.
                self._internal_log.failed(repr(err))
                last_read_ns = self._last_read_at_ns or self._clock.monotonic_ns()
                age_ms = (self._clock.monotonic_ns() - last_read_ns) // 1_000_000
                await self._publish_checked(
                    max(age_ms, self._limits.data_age_limit_ms + 1), stale=True
                )
            else:
                self._internal_log.worked()
            if self._closed:
                break
            next_due_ns += self._poll_period_ns
            now_ns = self._clock.monotonic_ns()
            if next_due_ns < now_ns:
                # Fell behind (slow PLC, stalled loop): skip the missed slots instead of bursting.
                next_due_ns = now_ns
            await self._clock.sleep((next_due_ns - now_ns) / 1e9)

    async def _watch_data_age_forever(self) -> None:
        while not self._closed:
            await self._clock.sleep(self._poll_period_ns / 1e9)
            if not self._closed:
                await self.check_data_age()

    async def write_heartbeat_once(self) -> None:
        """Write the next SUP_HEARTBEAT value (the loop calls this every heartbeat period)."""
        self._heartbeat_value = (self._heartbeat_value + 1) & U16_MASK
        try:
            # Not read back: COMM_WATCHDOG in the status block is the PLC's own confirmation.
            await self._link.write_block(SUP_HEARTBEAT.address, [self._heartbeat_value])
        except PlcLinkError:
            self._heartbeat_failures += 1
        except PlcError as err:
            self._heartbeat_failures += 1
            self._heartbeat_log.failed(str(err))
        else:
            self._heartbeat_writes += 1
            self._heartbeat_log.worked()

    async def _heartbeat_forever(self) -> None:
        while not self._closed:
            try:
                await self.write_heartbeat_once()
            except Exception as err:
                # Without the heartbeat the PLC stops the cycle: keep trying, never crash.
                self._heartbeat_failures += 1
                self._heartbeat_log.failed(repr(err))
            if self._closed:
                break
            await self._clock.sleep(self._sup_heartbeat_period_s)


def _degraded_at(previous: PlcView, safety: SafetySnapshot) -> int:
    """The view's degradation revision after `safety` follows `previous.safety`."""
    if safety.revision != previous.safety.revision and _degraded(previous.safety, safety):
        return safety.revision
    return previous.degraded_at_revision


def _degraded(before: SafetySnapshot, after: SafetySnapshot) -> bool:
    """Whether safety may have gone from ok to not ok between two snapshots."""
    if before.ok and not after.ok:
        return True
    # Both ok, yet SAFETY_STATUS changed in between: the PLC may have been unsafe between two
    # polls (the event counter is there so such transitions are never lost).
    return before.ok and after.ok and before.event_counter != after.event_counter
