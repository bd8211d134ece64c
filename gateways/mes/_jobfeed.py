"""The MES server's job events and job lists, from the jobs service's JobOrders subscription.

The jobs service pushes every change of any job, in order, removed jobs included (`removed`
set), as the whole JobStatus after the change (jobs/_book.py `follow`). Each new entry of a
job's history becomes one ISA95JobOrderStatusEventType; the entry that removes a job (Cancel,
Clear) is its removal event. JobOrderList and JobOrderResponseList are written from the same
stream, before the events of the changes that moved them, and after them JobOrderControl's
CurrentState for the job in focus. What an event says (the state it reports, its Severity) and
which job is in focus are gateways/mes/_jobevents.py's.

The stream is not the only source, because it can end: the jobs service restarts (its grant is
revoked and granted afresh), or it cuts off a follower more than 1000 changes behind without
telling it. So the feed subscribes, then lists once (`list()` after `subscribe`, so no change
falls in between) and reconciles: history entries the list shows and the feed has not emitted
are emitted, and jobs it knew that the list no longer has get a removal event. It does so at
start, after a revocation, when its own inbox of pushes overflows, and when a probe of the list
every `PROBE_PERIOD_S` shows a change the stream has not delivered one period later (the only
sign of a silent cut-off). A removal found this way is stamped when it was noticed. A job both
stored and removed while no subscription stood (after a jobs restart, until the gateway has
subscribed again) is not seen at all: the list has no removed jobs.

Pushes and listings overlap: a push may come after a listing that already showed it, or before
a listing that does not show it yet. `JobMirror` makes that safe. A job is followed per life
(its id and the time of its first history entry: an id stored again after a Cancel is a new
life), each life holds the status last shown, and the history entries of that status are the
ones emitted; an older or equal status of the same life changes nothing; a removed life is
remembered (`REMOVED_KEPT` of them) so that a late push of it is not shown again; and a listing
removes only lives the feed knew before it asked. The first listing is the starting point:
history from before the gateway's first view of the job book is not emitted.

No OPC UA method waits on any of this: the feed runs in its own tasks, every call to the jobs
service is bounded by `ANSWER_TIMEOUT_S`, and pushes are only queued, never awaited on.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from cell import CapabilityError, Clock, JobStatus
from cell._waits import first_of, within
from gateways.mes._jobevents import JobEvent as JobEvent
from gateways.mes._jobevents import entry_event, job_in_focus, removal_event

log = logging.getLogger(__name__)

T = TypeVar("T")
ANSWER_TIMEOUT_S = 1.0  # a subscribe or list call answers within this, or is given up
RETRY_S = 0.05  # between attempts to subscribe (a revoked grant fails at once; keep the gap short)
PROBE_PERIOD_S = 2.0  # the list is read this often to catch a stream that stopped silently
INBOX_MAX = 1000  # pushes waiting to be shown beyond which the stream is given up and relisted
REMOVED_KEPT = 1000  # removed lives remembered, so that a late push of one is not shown again

# A job order id and the wall time of its first history entry (its Store): one life of a job.
Life = tuple[str, int]
# How far a life has got: history entries, then the counts (which grow without an entry).
Version = tuple[int, int, int, int]


class JobSubscription(Protocol):
    """A live JobOrders subscription."""

    async def ended(self) -> None:
        """Return once no more changes can come through it (its grant was revoked)."""
        ...

    async def cancel(self) -> None:
        """End it; safe to call twice and on a dead service."""
        ...


class JobFeedPort(Protocol):
    """The jobs service as the feed uses it (JobOrders list and subscribe)."""

    async def list(self) -> list[JobStatus]:
        """The job order list (removed jobs excluded)."""
        ...

    async def subscribe(self, on_change: Callable[[JobStatus], Awaitable[None]]) -> JobSubscription:
        """Call `on_change` with every later change, in order."""
        ...


class JobShow(Protocol):
    """Where the feed shows the job book: the OPC UA lists and events."""

    async def show_jobs(self, jobs: list[JobStatus]) -> None:
        """Write JobOrderList and JobOrderResponseList."""
        ...

    async def emit_job_event(self, event: JobEvent) -> None:
        """Emit one status event."""
        ...

    async def show_job_in_focus(self, job: JobStatus | None) -> None:
        """Show `job`'s state as JobOrderControl's CurrentState; None: no job order at all."""
        ...


def life_of(job: JobStatus) -> Life:
    """The life a status belongs to."""
    return (job.order.job_order_id, job.history[0].at_ns if job.history else 0)


def _version(job: JobStatus) -> Version:
    return (len(job.history), job.runs_completed, job.parts_good, job.parts_bad)


@dataclass(frozen=True, slots=True)
class Suspects:
    """What a listing showed that the stream had not told yet; overdue a period later."""

    behind: dict[Life, Version]  # listed further on than the mirror had it
    gone: frozenset[Life]  # known before the listing was asked for, and not listed


# -- the pure part --------------------------------------------------------------------------


class JobMirror:
    """The job book as far as the feed has shown it; decides which events are due (no I/O)."""

    def __init__(self, removed_kept: int = REMOVED_KEPT) -> None:
        self._lives: dict[Life, JobStatus] = {}  # in store order; their history is emitted
        self._removed: collections.OrderedDict[Life, None] = collections.OrderedDict()
        self._removed_kept = removed_kept
        self._started = False  # the first listing (the starting point) taken
        self.revision = 0  # counts changes of what the lists show

    def lives(self) -> frozenset[Life]:
        """The lives followed now."""
        return frozenset(self._lives)

    def live(self) -> list[JobStatus]:
        """The jobs on the list, in store order."""
        return list(self._lives.values())

    def emitted(self, life: Life) -> int:
        """How many of the life's history entries have been emitted (0 for one not followed)."""
        held = self._lives.get(life)
        return len(held.history) if held is not None else 0

    def absorb(self, job: JobStatus) -> list[JobEvent]:
        """One pushed change: the events it is due (none for one already shown)."""
        return self._take(job)

    def reconcile(
        self, listed: Iterable[JobStatus], known_before: frozenset[Life], now_ns: int
    ) -> list[JobEvent]:
        """One listing, asked for when the mirror followed `known_before`: the events due.

        A life of `known_before` the list lacks was removed before the list was taken; when is
        not known, so its removal event is stamped `now_ns`, or just before the first entry of
        a later life of the same id when the list has one. A life learnt since the listing was
        asked for may be newer than the list, and is left to the stream.
        """
        listed = list(listed)
        on_list = {life_of(job) for job in listed}
        stored_again = {job_id: at_ns for job_id, at_ns in on_list}
        events: list[JobEvent] = []
        for life in sorted(known_before - on_list, key=lambda life: life[1]):
            held = self._lives.get(life)
            if held is not None:
                self._forget(life)
                if self._started:
                    job_id = life[0]
                    removed_by_ns = stored_again.get(job_id, now_ns + 1) - 1
                    events.append(removal_event(held, min(now_ns, removed_by_ns)))
        for job in listed:
            events.extend(self._take(job))
        # Keep store order: the listed lives as listed, then those only the stream has shown.
        order = {life: index for index, life in enumerate(life_of(job) for job in listed)}
        self._lives = dict(
            sorted(self._lives.items(), key=lambda item: order.get(item[0], len(order)))
        )
        self._started = True
        return sorted(events, key=lambda event: event.at_ns)

    def suspects(self, listed: Iterable[JobStatus], known_before: frozenset[Life]) -> Suspects:
        """What a probe's listing shows that the mirror does not have yet."""
        behind: dict[Life, Version] = {}
        on_list: set[Life] = set()
        for job in listed:
            life = life_of(job)
            on_list.add(life)
            if life in self._removed:
                continue
            held = self._lives.get(life)
            if held is None or _version(job) > _version(held):
                behind[life] = _version(job)
        gone = frozenset(life for life in known_before - on_list if life in self._lives)
        return Suspects(behind, gone)

    def overdue(self, suspects: Suspects) -> bool:
        """Whether the stream still has not delivered what `suspects` named."""
        for life, version in suspects.behind.items():
            if life in self._removed:
                continue
            held = self._lives.get(life)
            if held is None or _version(held) < version:
                return True
        return any(life in self._lives for life in suspects.gone)

    def _take(self, job: JobStatus) -> list[JobEvent]:
        life = life_of(job)
        if life in self._removed:
            return []  # a late push of a life already removed
        held = self._lives.get(life)
        if held is not None and _version(job) <= _version(held):
            return []  # shown already (a push the listing had, or a listing behind a push)
        seen = len(held.history) if held is not None else 0
        events: list[JobEvent] = []
        if self._started:
            last = len(job.history) - 1
            for index in range(seen, last + 1):
                events.append(entry_event(job, index, removing=job.removed and index == last))
        if job.removed:
            self._forget(life)
        else:
            self._lives[life] = job
        self.revision += 1
        return events

    def _forget(self, life: Life) -> None:
        self._lives.pop(life, None)
        self._removed[life] = None
        self._removed.move_to_end(life)
        while len(self._removed) > self._removed_kept:
            self._removed.popitem(last=False)
        self.revision += 1


# -- the feed -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Listing:
    """A listing's answer, queued behind the pushes that came before it."""

    jobs: list[JobStatus]
    known_before: frozenset[Life]


class _Stream:
    """One subscription's intake; pushes of a stream given up are dropped."""

    def __init__(self) -> None:
        self.open = True
        self.overflowed = asyncio.Event()


@dataclass(frozen=True, slots=True)
class JobFeedStatistics:
    """Diagnostics of the job feed."""

    subscriptions: int  # made since start (one more after each loss)
    following: bool  # subscribed and listed now
    events: int  # status events emitted
    inbox: int  # pushes and listings waiting to be shown
    lives: int  # jobs on the list


class JobFeed:
    """Follows the job book through the JobOrders subscription and shows it (module docstring).

    `run` holds its two tasks (the intake and the showing) for the service's life.
    """

    def __init__(
        self,
        jobs: JobFeedPort,
        show: JobShow,
        clock: Clock,
        *,
        probe_period_s: float = PROBE_PERIOD_S,
        inbox_max: int = INBOX_MAX,
        mirror: JobMirror | None = None,
    ) -> None:
        self._jobs = jobs
        self._show = show
        self._clock = clock
        self._probe_period_s = probe_period_s
        self._inbox_max = inbox_max
        self._mirror = mirror or JobMirror()
        self._inbox: collections.deque[JobStatus | _Listing] = collections.deque()
        self._ready = asyncio.Event()
        self._lost = False
        self._subscriptions = 0
        self._following = False
        self._events = 0

    @property
    def mirror(self) -> JobMirror:
        """The job book as shown so far."""
        return self._mirror

    def statistics(self) -> JobFeedStatistics:
        """Counts for diagnostics."""
        return JobFeedStatistics(
            subscriptions=self._subscriptions,
            following=self._following,
            events=self._events,
            inbox=len(self._inbox),
            lives=len(self._mirror.lives()),
        )

    async def run(self) -> None:
        """Follow and show the job book until cancelled."""
        async with asyncio.TaskGroup() as tasks:
            tasks.create_task(self._show_forever())
            tasks.create_task(self._follow_forever())

    # -- intake -------------------------------------------------------------------------------

    async def _follow_forever(self) -> None:
        while True:
            try:
                why = await self._follow_once()
            except Exception as err:  # unforeseen: a feed that stopped would send no event again
                log.exception("following the job changes failed")
                why = f"{type(err).__name__}: {err}"
            if not self._lost:  # logged once when it starts, once when it is back
                log.warning("job changes not followed (%s); subscribing again", why)
                self._lost = True
            await self._clock.sleep(RETRY_S)

    async def _follow_once(self) -> str:
        """Subscribe, reconcile, then follow until the stream ends; why it ended."""
        stream = _Stream()
        try:
            subscription = await within(
                self._clock, ANSWER_TIMEOUT_S, self._jobs.subscribe(self._receiver(stream))
            )
        except (CapabilityError, TimeoutError) as err:
            stream.open = False
            return f"cannot subscribe: {err or 'no answer in time'}"
        self._subscriptions += 1
        try:
            return await self._follow(stream, subscription)
        finally:
            # From here its pushes are dropped: the next subscription's listing has them.
            stream.open = False
            self._following = False
            with contextlib.suppress(TimeoutError):
                await within(self._clock, ANSWER_TIMEOUT_S, subscription.cancel())

    def _receiver(self, stream: _Stream) -> Callable[[JobStatus], Awaitable[None]]:
        async def on_change(job: JobStatus) -> None:
            # Never waits: a push that waited here would hold up the jobs service's sender.
            if not stream.open or stream.overflowed.is_set():
                return
            if len(self._inbox) >= self._inbox_max:
                stream.overflowed.set()
                return
            self._put(job)

        return on_change

    async def _follow(self, stream: _Stream, subscription: JobSubscription) -> str:
        """List and reconcile, then wait for the end of the stream; why it ended."""
        known_before = self._mirror.lives()
        try:
            listed = await within(self._clock, ANSWER_TIMEOUT_S, self._jobs.list())
        except (CapabilityError, TimeoutError) as err:
            return f"cannot list the jobs: {err or 'no answer in time'}"
        self._put(_Listing(listed, known_before))
        self._following = True
        if self._lost:
            log.info("job changes followed again")
            self._lost = False
        ended: str = await first_of(
            self._until(subscription.ended(), "the jobs service's grant was revoked"),
            self._until(stream.overflowed.wait(), f"more than {self._inbox_max} changes queued"),
            self._probe(),
        )
        return ended

    async def _probe(self) -> str:
        """Read the list every period; return once something it showed is a period overdue."""
        suspects: Suspects | None = None
        while True:
            await self._clock.sleep(self._probe_period_s)
            # With pushes still queued the mirror is behind the stream, not the stream behind.
            if suspects is not None and not self._inbox and self._mirror.overdue(suspects):
                return (
                    f"a change the job list showed was not pushed within {self._probe_period_s} s"
                )
            known_before = self._mirror.lives()
            try:
                listed = await within(self._clock, ANSWER_TIMEOUT_S, self._jobs.list())
            except (CapabilityError, TimeoutError):
                suspects = None  # slow or away: that is for ended() and the next probe
                continue
            suspects = self._mirror.suspects(listed, known_before)

    @staticmethod
    async def _until(wait: Awaitable[Any], why: str) -> str:
        await wait
        return why

    def _put(self, item: JobStatus | _Listing) -> None:
        self._inbox.append(item)
        self._ready.set()

    # -- showing ------------------------------------------------------------------------------

    async def _show_forever(self) -> None:
        shown = -1
        while True:
            while not self._inbox:
                self._ready.clear()
                await self._ready.wait()
            events: list[JobEvent] = []
            while self._inbox:  # everything queued now, in order, then one write of the lists
                item = self._inbox.popleft()
                if isinstance(item, _Listing):
                    now_ns = self._clock.wall_ns()
                    events.extend(self._mirror.reconcile(item.jobs, item.known_before, now_ns))
                else:
                    events.extend(self._mirror.absorb(item))
            # A failed write is logged and the feed goes on: the next change writes the lists
            # again; an event that could not be emitted is not emitted twice.
            if self._mirror.revision != shown:
                shown = self._mirror.revision
                live = self._mirror.live()
                try:
                    await self._show.show_jobs(live)
                except Exception:
                    log.exception("writing the job order lists failed")
                try:
                    await self._show.show_job_in_focus(job_in_focus(live))
                except Exception:
                    log.exception("writing JobOrderControl's CurrentState failed")
            for event in events:
                try:
                    await self._show.emit_job_event(event)
                except Exception:
                    log.exception("emitting a job status event failed: %s", event.message)
                else:
                    self._events += 1
