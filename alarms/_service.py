"""The alarms service process: the engine fed from the mirrored safety, status and drive
feeds, its journal, the ledger record of every operator action, and the AlarmView/AlarmActions caps.

At start the service takes back from the journal the points a previous run left standing
(latched, unacknowledged, shelved, out of service) and judges them on the first reading that
comes from the PLC, so that its own not-yet-connected feeds do not clear or re-raise them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from typing import Any

from alarms._definitions import AlarmDefinition, AlarmInputs, apply_overrides
from alarms._drivedefs import definitions_for
from alarms._engine import AlarmEngine, EngineSettings, PointSnapshot
from alarms._journal import QUERY_LIMIT_MAX, AlarmJournal, journal_path, open_journal
from alarms._kpis import compute_kpis
from cell import (
    ActionRefusal,
    ActionResult,
    ActiveAlarms,
    Actor,
    AlarmAction,
    AlarmInfo,
    AlarmKpis,
    AlarmViewServer,
    AuditEntryDraft,
    CapabilityRevoked,
    CellStatus,
    Clock,
    DriveBoard,
    Exports,
    Feed,
    JournalEntry,
    JournalQuery,
    Role,
    SafetySnapshot,
    ServiceContext,
    SupervisorEventsServer,
    alarm_actions_minter,
    drive_nodes,
    mirror_drives,
    mirror_safety,
    mirror_status,
    unknown_safety,
)
from cell._approvalcaps import IdentityClient
from cell._approvaltypes import Session
from cell._drivemirror import DEFAULT_DRIVE_AGE_LIMIT_MS

log = logging.getLogger(__name__)

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]
_DAY_NS = 24 * 3600 * 1_000_000_000
# Rows this far before a KPI window still count for the stale figure (an alarm standing since).
STALE_LOOKBACK_NS = 7 * _DAY_NS
# How long the first reading waits at start for data from the PLC (the mirrors connect in
# milliseconds); past it the engine judges what it has, as it does when the link is lost.
START_SETTLE_S = 2.0


class AlarmService:
    """The engine, its journal and its ledger record, driven by the safety and status feeds."""

    def __init__(
        self,
        definitions: Iterable[AlarmDefinition],
        journal: AlarmJournal,
        clock: Clock,
        record: Recorder | None,
        settings: EngineSettings | None = None,
        *,
        events_told: bool = False,
        drive_age_limit_ms: int = DEFAULT_DRIVE_AGE_LIMIT_MS,
    ) -> None:
        """`events_told`: a launcher tells the supervisor events in force as soon as the
        service is up (it always does), and the first reading waits for them.
        `drive_age_limit_ms`: a drive board the gateway has not stood behind for this long
        says nothing about the drives (`[canopen] data_age_limit_ms`)."""
        self._drive_age_limit_ns = drive_age_limit_ms * 1_000_000
        self._engine = AlarmEngine(definitions, clock, settings)
        self._journal = journal
        self._clock = clock
        self._record = record
        self._wake = asyncio.Event()
        self._events: frozenset[str] = frozenset()
        self._events_known = not events_told
        self._safety: Feed[SafetySnapshot] = Feed(unknown_safety())
        # Each point as last queued for the journal's `points` table (only standing ones).
        self._stored: dict[str, PointSnapshot] = {}
        self.alarms: Feed[ActiveAlarms] = Feed(())

    @property
    def engine(self) -> AlarmEngine:
        """The engine, for diagnostics and tests."""
        return self._engine

    async def restore(self) -> None:
        """Take back what the journal says was standing when the service last stopped.

        Call it once, before `run` and before serving anyone.
        """
        standing = await self._journal.standing()
        self._stored = {point.key: point for point in standing}
        entries = self._engine.restore(standing)
        # A key with no definition now is forgotten, so that it cannot come back stale.
        gone = [PointSnapshot(key) for key in self._stored if key not in self._engine.keys]
        for point in gone:
            del self._stored[point.key]
        await self._commit(entries, gone)
        if entries:
            log.info("alarms carried over from the last run", extra={"alarms": len(entries)})

    async def run(
        self,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        drives: Feed[DriveBoard] | None = None,
    ) -> None:
        """Feed every reading and every due timer to the engine, for the service's life."""
        self._safety = safety
        async with asyncio.TaskGroup() as group:
            for feed in (safety, status, drives):
                if feed is not None:
                    group.create_task(self._watch(feed))
            await self._first_reading(safety, status, drives)
            while True:
                self._wake.clear()
                board = drives.latest if drives is not None else None
                inputs = AlarmInputs(
                    safety.latest, status.latest, self._events, board, self._live(board)
                )
                await self._commit(self._engine.update(inputs))
                await self._sleep_until_due()

    def _live(self, board: DriveBoard | None) -> bool:
        # The mirror publishes the board "lost" once it outlives the limit; the same age
        # judged here tells that copy from a board on which the gateway reports its bus down.
        if board is None or board.checked_at_mono_ns <= 0:
            return False
        age_ns = self._clock.monotonic_ns() - board.checked_at_mono_ns
        return age_ns < self._drive_age_limit_ns

    async def set_events(self, events: frozenset[str]) -> None:
        """The supervisor events in force (service restarts, ledger-verify failures)."""
        self._events = events
        self._events_known = True
        self._wake.set()

    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str,
        duration_s: int,
        session_token: str = "",
    ) -> ActionResult:
        """Take an action for a named person (the role checked here too), and record it.

        `session_token` is verified at the capability boundary (AlarmActionsServer), which
        hands this method the person and roles of the session; in-process callers pass none.
        """
        if not actor.person:
            result = ActionResult.refused(ActionRefusal.ROLE, "an alarm action needs a person")
        else:
            result, entries = self._engine.act(
                key, action, actor.person, roles, comment, float(duration_s)
            )
            # "Done" means on disk: a restart right after it does not undo what the person did.
            await self._commit(entries, durable=True)
            self._wake.set()  # a shelve timer may have started or ended
        return await self._recorded(key, action, actor, comment, duration_s, result)

    async def active(self) -> list[AlarmInfo]:
        """The alarm list as last published: highest priority first, then oldest."""
        return list(self.alarms.latest)

    async def journal(self, query: JournalQuery) -> list[JournalEntry]:
        """Search the journal."""
        return await self._journal.query(query)

    async def kpis(self, from_ns: int, to_ns: int) -> AlarmKpis:
        """The KPIs over [from_ns, to_ns]; zeros mean the last 24 h."""
        to_ns = to_ns or self._clock.wall_ns()
        from_ns = from_ns or to_ns - _DAY_NS
        if to_ns <= from_ns:
            from_ns = to_ns - 1
        rows = await self._journal.query(
            JournalQuery(from_ns=from_ns - STALE_LOOKBACK_NS, to_ns=to_ns, limit=QUERY_LIMIT_MAX)
        )
        return compute_kpis(rows, from_ns, to_ns)

    async def _commit(
        self,
        entries: list[JournalEntry],
        forget: Iterable[PointSnapshot] = (),
        *,
        durable: bool = False,
    ) -> None:
        points = [*self._changed_points(entries), *forget]
        if not entries and not points:
            return
        # Queued before any await, so the journal stores steps in the engine's order; waits
        # when the journal's queue is full: the engine slows down, no row is lost.
        await self._journal.append_many(entries, points, durable=durable)
        for entry in entries:
            if entry.event in ("activate", "clear", "reset"):
                log.info(
                    "alarm %s %s",
                    entry.key,
                    entry.event,
                    extra={"priority": entry.priority.value, "state": entry.state.value},
                )
        await self.alarms.publish(tuple(self._engine.active()))

    def _changed_points(self, entries: list[JournalEntry]) -> list[PointSnapshot]:
        # The snapshot of every point with a transition, or whose standing changed without one
        # (a detail, a one-shot shelve seeing its alarm); a change of the condition alone under
        # an overlay or a held latch is not worth a write.
        touched = {entry.key for entry in entries}
        changed: list[PointSnapshot] = []
        for point in self._engine.snapshots():
            stored = self._stored.get(point.key)
            if not point.standing:
                if stored is not None:
                    del self._stored[point.key]
                    changed.append(point)
            elif stored is None or point.key in touched or not point.same_standing(stored):
                self._stored[point.key] = point
                changed.append(point)
        return changed

    async def _recorded(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        comment: str,
        duration_s: int,
        result: ActionResult,
    ) -> ActionResult:
        if self._record is None:
            return result
        safety = self._safety.latest
        draft = AuditEntryDraft(
            action=f"alarm.{action.value}",
            result="done" if result.done else f"refused: {result.reason}",
            person=actor.person,
            parameters={
                "key": key,
                "comment": comment,
                "duration_s": duration_s,
                "via": actor.service,
                "terminal": actor.terminal,
            },
            cell_mode=safety.mode.value,
            safety_revision=safety.revision,
        )
        try:
            await self._record(draft)
        except Exception as err:
            # The journal already holds the action with the person and comment; say so.
            log.warning("alarm action %s on %s not in the ledger: %s", action.value, key, err)
            note = "not recorded in the audit ledger (unavailable); kept in the alarm journal"
            return ActionResult(result.done, f"{result.reason} {note}".strip(), result.refusal)
        return result

    async def _first_reading(
        self,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        drives: Feed[DriveBoard] | None,
    ) -> None:
        # Until the mirrors are connected the feeds hold "unknown", and until the launcher has
        # spoken no supervisor event is known: judged on that, alarms carried over the restart
        # would clear and come back, and a suppressed one re-raise.
        deadline_ns = self._clock.monotonic_ns() + int(START_SETTLE_S * 1e9)
        while not (
            safety.latest.link_up
            and status.latest.link_up
            and self._events_known
            and (drives is None or self._live(drives.latest))
        ):
            left_s = (deadline_ns - self._clock.monotonic_ns()) / 1e9
            if left_s <= 0:
                log.info(
                    "no data from the PLC or the launcher yet; alarms are judged on what is known"
                )
                return
            self._wake.clear()
            wake = asyncio.ensure_future(self._wait_wake())
            timer = asyncio.ensure_future(self._clock.sleep(left_s))
            try:
                await asyncio.wait([wake, timer], return_when=asyncio.FIRST_COMPLETED)
            finally:
                wake.cancel()
                timer.cancel()

    async def _watch(self, feed: Feed[Any]) -> None:
        async for _ in feed.follow():
            self._wake.set()

    async def _sleep_until_due(self) -> None:
        due = self._engine.next_due_ns()
        waits: list[asyncio.Task[None]] = [asyncio.ensure_future(self._wait_wake())]
        if due is not None:
            delay_s = max(0.0, (due - self._clock.monotonic_ns()) / 1e9)
            waits.append(asyncio.ensure_future(self._clock.sleep(delay_s)))
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for wait in waits:
                wait.cancel()

    async def _wait_wake(self) -> None:
        await self._wake.wait()


class _SessionCheck:
    """Asks the identity service who a console session belongs to, with a fresh grant after a
    restart of the approval service (a check is safe to ask twice)."""

    def __init__(self, context: ServiceContext) -> None:
        self._context = context
        self._identity = IdentityClient(context.grants.raw("identity"))

    async def __call__(self, token: str) -> Session | None:
        """The session behind the token, or None."""
        if not token:
            return None
        try:
            return await self._identity.check(token)
        except CapabilityRevoked:
            self._identity = IdentityClient(await self._context.grants.regrant("identity"))
            return await self._identity.check(token)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Mirror safety, status and the drives, run the engine and its journal, serve the alarm
    caps."""
    settings = context.settings
    nodes = drive_nodes(settings)
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    drives: Feed[DriveBoard] = Feed(
        DriveBoard.unknown(nodes, "", "nothing heard from gateways.canopen yet")
    )
    context.tasks.create_task(
        mirror_safety(context.grants, safety, context.clock, settings.plc_data_age_limit_ms)
    )
    context.tasks.create_task(mirror_status(context.grants, status, context.clock))
    context.tasks.create_task(
        mirror_drives(context.grants, drives, context.clock, settings.canopen_data_age_limit_ms)
    )
    async with open_journal(journal_path(settings.state_path)) as journal:
        definitions = definitions_for(nodes)
        if settings.alarm_overrides_json:
            # A bad override stops the service at start with the reason, never silently.
            overrides = json.loads(settings.alarm_overrides_json)
            definitions = apply_overrides(definitions, overrides)
            log.info("alarm definitions overridden", extra={"alarms": sorted(overrides)})
        service = AlarmService(
            definitions,
            journal,
            context.clock,
            context.recorder(),
            events_told=True,
            drive_age_limit_ms=settings.canopen_data_age_limit_ms,
        )
        await service.restore()
        context.tasks.create_task(service.run(safety, status, drives if nodes else None))
        yield Exports(
            servers={
                "alarmView": AlarmViewServer(service.alarms, service, context.tasks),
                "alarmActionsMinter": alarm_actions_minter(
                    service, context.recorder(), _SessionCheck(context)
                ),
                "supervisorEvents": SupervisorEventsServer(service),
            }
        )
