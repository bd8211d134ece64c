"""The job feed on an injected clock, against a fake job book that pushes like jobs/_book.py:
one event per history entry, in order, each once, across lost subscriptions and relistings."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
from collections.abc import AsyncIterator, Awaitable, Callable

import pytest

from cell import Actor, FakeClock, JobOrder, JobResult, JobState, JobStatus, JobSubstate
from cell._jobtypes import StateChange
from gateways.mes import _jobevents as jobevents
from gateways.mes import _jobfeed as jobfeed
from gateways.mes._jobevents import JobEvent, job_in_focus, severity_of
from gateways.mes._jobfeed import JobFeed, JobMirror, life_of

NAS, AS, RUNNING = JobState.NOT_ALLOWED_TO_START, JobState.ALLOWED_TO_START, JobState.RUNNING
MES = Actor(service="gateways.mes", person="mes", terminal="opcua")


class _Subscription:
    def __init__(self, on_change: Callable[[JobStatus], Awaitable[None]]) -> None:
        self.on_change = on_change
        self.revoked = asyncio.Event()
        self.cancelled = False

    async def ended(self) -> None:
        await self.revoked.wait()

    async def cancel(self) -> None:
        self.cancelled = True


class _Book:
    """Job orders that change the way the jobs service's do, pushed to the live subscribers."""

    def __init__(self, clock: FakeClock) -> None:
        self._at_ns = clock.wall_ns()
        self._live: dict[str, JobStatus] = {}
        self.subscribers: list[_Subscription] = []
        self.subscriptions = 0
        self.listings = 0
        self.list_gate: asyncio.Event | None = None  # set: list answers only once it is set

    # -- the port -----------------------------------------------------------------------------

    async def list(self) -> list[JobStatus]:
        self.listings += 1
        taken = list(self._live.values())  # the snapshot is taken when the call arrives
        if self.list_gate is not None:
            await self.list_gate.wait()
        return taken

    async def subscribe(self, on_change: Callable[[JobStatus], Awaitable[None]]) -> _Subscription:
        subscription = _Subscription(on_change)
        self.subscribers.append(subscription)
        self.subscriptions += 1
        return subscription

    # -- what happens to the jobs -------------------------------------------------------------

    async def store(self, job_id: str) -> JobStatus:
        order = JobOrder(job_order_id=job_id, program=2, runs_planned=3)
        return await self._save(JobStatus(order, NAS, JobSubstate.NONE), NAS, "stored")

    async def move(
        self,
        job_id: str,
        state: JobState,
        reason: str,
        substate: JobSubstate = JobSubstate.NONE,
        result: JobResult = JobResult.UNKNOWN,
    ) -> JobStatus:
        job = dataclasses.replace(self._live[job_id], result=result)
        return await self._save(job, state, reason, substate=substate)

    async def cancel(self, job_id: str) -> JobStatus:
        job = self._live[job_id]
        return await self._save(job, job.state, "cancelled", removed=True)

    async def count(self, job_id: str, runs: int) -> JobStatus:
        job = dataclasses.replace(self._live[job_id], runs_completed=runs, parts_good=runs)
        self._live[job_id] = job
        await self._push(job)
        return job

    async def _save(
        self,
        job: JobStatus,
        state: JobState,
        reason: str,
        removed: bool = False,
        substate: JobSubstate = JobSubstate.NONE,
    ) -> JobStatus:
        self._at_ns += 1_000  # each change a microsecond after the last
        change = StateChange(self._at_ns, state, substate, reason, MES)
        after = dataclasses.replace(
            job, state=state, substate=substate, history=(*job.history, change), removed=removed
        )
        if removed:
            del self._live[job.order.job_order_id]
        else:
            self._live[job.order.job_order_id] = after
        await self._push(after)
        return after

    async def _push(self, job: JobStatus) -> None:
        for subscription in list(self.subscribers):
            await subscription.on_change(job)

    def restart(self) -> None:
        """The jobs service dies: its grants are revoked, nothing more is pushed."""
        for subscription in self.subscribers:
            subscription.revoked.set()
        self.subscribers.clear()

    def cut_off(self) -> None:
        """The follower is cut off for lagging: pushes stop, and nobody is told."""
        self.subscribers.clear()


class _Show:
    """The OPC UA side: lists written and events emitted, in order."""

    def __init__(self) -> None:
        self.lists: list[list[str]] = []
        self.events: list[JobEvent] = []
        self.focus: list[str | None] = []  # JobOrderControl's CurrentState as written

    async def show_jobs(self, jobs: list[JobStatus]) -> None:
        self.lists.append([job.order.job_order_id for job in jobs])

    async def emit_job_event(self, event: JobEvent) -> None:
        self.events.append(event)

    async def show_job_in_focus(self, job: JobStatus | None) -> None:
        self.focus.append(None if job is None else f"{job.order.job_order_id} {job.state.value}")

    @property
    def messages(self) -> list[str]:
        return [event.message for event in self.events]


async def _settle() -> None:
    for _ in range(20):
        await asyncio.sleep(0)


@contextlib.asynccontextmanager
async def _running(feed: JobFeed) -> AsyncIterator[None]:
    task = asyncio.ensure_future(feed.run())
    await _settle()
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def _setup(**options: int | float) -> tuple[FakeClock, _Book, _Show, JobFeed]:
    clock = FakeClock()
    book = _Book(clock)
    show = _Show()
    return clock, book, show, JobFeed(book, show, clock, **options)  # type: ignore[arg-type]


async def test_the_first_listing_is_the_starting_point_and_later_pushes_are_events() -> None:
    _, book, show, feed = _setup()
    await book.store("A")
    async with _running(feed):
        assert show.events == [], "history from before the gateway's first view is not emitted"
        assert show.lists[-1] == ["A"]
        await book.move("A", AS, "started")
        await _settle()
        assert show.messages == ["A -> AllowedToStart (started)"]


async def test_a_store_and_a_cancel_within_a_millisecond_are_two_events_in_order() -> None:
    _, book, show, feed = _setup()
    async with _running(feed):
        stored = await book.store("FAST")
        cancelled = await book.cancel("FAST")  # no await of the feed in between
        assert cancelled.history[-1].at_ns - stored.history[0].at_ns < 1_000_000
        await _settle()
        assert show.messages == [
            "FAST -> NotAllowedToStart (stored)",
            "FAST removed from the job order list (cancelled)",
        ]
        assert [e.at_ns for e in show.events] == [c.at_ns for c in cancelled.history]
        assert show.lists[-1] == []
        assert feed.mirror.lives() == frozenset(), "a removed job is forgotten"


async def test_after_a_lost_subscription_the_listing_emits_exactly_what_was_missed() -> None:
    clock, book, show, feed = _setup()
    await book.store("A")
    await book.store("B")
    async with _running(feed):
        await book.move("A", AS, "started")
        await _settle()
        assert show.messages == ["A -> AllowedToStart (started)"]

        book.restart()  # the subscription ends; while the jobs service is away ...
        await _settle()
        await book.move("A", RUNNING, "running")  # ... one more history entry
        await book.cancel("B")  # ... and one job removed
        await clock.advance(jobfeed.RETRY_S)  # subscribed again, listed, reconciled
        await _settle()

        assert book.subscriptions == 2 and book.listings == 2
        assert show.messages == [
            "A -> AllowedToStart (started)",
            "A -> Running (running)",
            "B removed from the job order list",
        ]
        assert show.lists[-1] == ["A"]
        assert feed.mirror.emitted(life_of((await book.list())[0])) == 3

        # Late pushes of what the listing showed change nothing; the next change is one event.
        again = book.subscribers[0]
        for job in await book.list():
            await again.on_change(job)
        await book.move("A", JobState.ENDED, "done")
        await _settle()
        assert show.messages[3:] == ["A -> Ended (done)"]


async def test_pushes_that_overtake_the_listing_are_neither_lost_nor_doubled() -> None:
    clock, book, show, feed = _setup()
    await book.store("A")
    async with _running(feed):
        book.restart()
        await _settle()
        await book.move("A", AS, "started")  # missed: no subscription
        book.list_gate = asyncio.Event()  # the next listing is slow to answer
        await clock.advance(jobfeed.RETRY_S)
        await _settle()
        assert book.subscriptions == 2 and book.listings == 2
        # Changes after the listing was taken, pushed before its answer arrives.
        await book.move("A", RUNNING, "running")
        await book.store("C")
        book.list_gate.set()
        await _settle()
        assert show.messages == [
            "A -> AllowedToStart (started)",
            "A -> Running (running)",
            "C -> NotAllowedToStart (stored)",
        ]
        assert show.lists[-1] == ["A", "C"], "C is not taken for removed by a listing before it"


async def test_a_silent_cut_off_is_caught_by_the_probe_and_relisted() -> None:
    clock, book, show, feed = _setup()
    await book.store("A")
    async with _running(feed):
        # A working stream: probes find nothing overdue, whatever changes in between.
        for step in range(3):
            await book.count("A", step + 1)
            await clock.advance(jobfeed.PROBE_PERIOD_S)
            await _settle()
        assert book.subscriptions == 1

        book.cut_off()
        await book.move("A", AS, "started")
        await book.store("B")
        await clock.advance(jobfeed.PROBE_PERIOD_S)  # the probe sees what was not pushed
        await _settle()
        assert book.subscriptions == 1 and show.events == []
        await clock.advance(jobfeed.PROBE_PERIOD_S)  # a period later it is overdue
        await clock.advance(jobfeed.RETRY_S)
        await _settle()
        assert book.subscriptions == 2
        assert show.messages == ["A -> AllowedToStart (started)", "B -> NotAllowedToStart (stored)"]
        assert show.lists[-1] == ["A", "B"]


async def test_a_full_inbox_gives_up_the_stream_and_relists_without_doubles() -> None:
    clock, book, show, feed = _setup(inbox_max=2)
    async with _running(feed):
        for job_id in ("A", "B", "C", "D"):  # pushed faster than they are shown
            await book.store(job_id)
        await _settle()
        await clock.advance(jobfeed.RETRY_S)
        await _settle()
        assert book.subscriptions == 2
        assert show.messages == [f"{j} -> NotAllowedToStart (stored)" for j in "ABCD"]
        assert show.lists[-1] == ["A", "B", "C", "D"]


async def test_pushes_of_an_ended_subscription_are_dropped() -> None:
    clock, book, show, feed = _setup()
    async with _running(feed):
        old = book.subscribers[0]
        book.restart()
        await _settle()
        assert old.cancelled
        await old.on_change(await book.store("LATE"))  # a push still in flight
        await _settle()
        assert show.events == []
        await clock.advance(jobfeed.RETRY_S)
        await _settle()
        assert show.messages == ["LATE -> NotAllowedToStart (stored)"], "the listing has it"


async def test_an_id_stored_again_while_away_is_a_removal_and_a_new_job() -> None:
    clock, book, show, feed = _setup()
    await book.store("A")
    async with _running(feed):
        book.restart()
        await _settle()
        await book.cancel("A")
        await book.store("A")
        await clock.advance(jobfeed.RETRY_S)
        await _settle()
        assert show.messages == [
            "A removed from the job order list",
            "A -> NotAllowedToStart (stored)",
        ]
        assert show.lists[-1] == ["A"]


async def test_counts_rewrite_the_lists_without_an_event() -> None:
    _, book, show, feed = _setup()
    await book.store("A")
    async with _running(feed):
        writes = len(show.lists)
        await book.count("A", 1)
        await _settle()
        assert len(show.lists) == writes + 1 and show.events == []
        assert feed.mirror.live()[0].runs_completed == 1


def _job(job_id: str, *at_ns: int, removed: bool = False) -> JobStatus:
    order = JobOrder(job_order_id=job_id, program=1, runs_planned=1)
    history = tuple(StateChange(at, NAS, JobSubstate.NONE, "", MES) for at in at_ns)
    return JobStatus(order, NAS, JobSubstate.NONE, history=history, removed=removed)


def test_the_mirror_forgets_removed_jobs_and_keeps_a_bounded_memory_of_them() -> None:
    mirror = JobMirror(removed_kept=2)
    mirror.reconcile([], frozenset(), now_ns=0)
    for index in range(5):
        job_id = f"J-{index}"
        assert len(mirror.absorb(_job(job_id, 10 + index))) == 1
        assert len(mirror.absorb(_job(job_id, 10 + index, 20 + index, removed=True))) == 1
        assert mirror.lives() == frozenset()
    assert len(mirror._removed) == 2
    # A late push of a life still remembered is not shown again.
    assert mirror.absorb(_job("J-4", 14)) == []


# -- what the events say ----------------------------------------------------------------------


async def test_a_removal_reports_the_state_it_leaves_not_the_last_one() -> None:
    _, book, show, feed = _setup()
    async with _running(feed):
        await book.store("R")
        await book.move("R", JobState.ENDED, "done", result=JobResult.SUCCESSFUL)
        await book.cancel("R")  # the fake removes from any state, like Clear from Ended
        await _settle()
        ended, removal = show.events[-2], show.events[-1]
        assert (ended.state, ended.removed, ended.severity) == (JobState.ENDED, False, 100)
        assert removal.removed, "the removal event reports EndState, not Ended again"
        assert removal.state is JobState.ENDED, "the state it was removed from, for the log"
        assert removal.severity == jobevents.SEVERITY_ROUTINE
        assert [e.removed for e in show.events] == [False, False, True]


async def test_a_removal_found_by_a_listing_is_a_removal_too() -> None:
    clock, book, show, feed = _setup()
    await book.store("GONE")
    async with _running(feed):
        book.restart()
        await _settle()
        await book.cancel("GONE")
        await clock.advance(jobfeed.RETRY_S)
        await _settle()
        assert [(e.message, e.removed, e.severity) for e in show.events] == [
            ("GONE removed from the job order list", True, 100)
        ]


async def test_each_event_carries_the_severity_of_what_it_reports() -> None:
    _, book, show, feed = _setup()
    held, suspended = JobSubstate.HELD, JobSubstate.SUSPENDED
    async with _running(feed):
        await book.store("S")
        await book.move("S", AS, "started", JobSubstate.WAITING)
        await book.move("S", RUNNING, "running")
        await book.move("S", JobState.INTERRUPTED, "paused", held)
        await book.move("S", RUNNING, "resumed")
        await book.move("S", JobState.INTERRUPTED, "safety stop", suspended)
        await book.move("S", JobState.ABORTED, "aborted", result=JobResult.UNSUCCESSFUL)
        await book.cancel("S")
        await _settle()
    assert [(e.message, e.severity) for e in show.events] == [
        ("S -> NotAllowedToStart (stored)", 100),
        ("S -> AllowedToStart (started)", 100),
        ("S -> Running (running)", 100),
        ("S -> Interrupted (paused)", 300),
        ("S -> Running (resumed)", 100),
        ("S -> Interrupted (safety stop)", 500),
        ("S -> Aborted (aborted)", 700),
        ("S removed from the job order list (cancelled)", 100),
    ]


@pytest.mark.parametrize(
    ("state", "substate", "result", "severity"),
    [
        (NAS, JobSubstate.NONE, JobResult.UNKNOWN, 100),
        (AS, JobSubstate.WAITING, JobResult.UNKNOWN, 100),
        (AS, JobSubstate.READY, JobResult.UNKNOWN, 100),
        (RUNNING, JobSubstate.NONE, JobResult.UNKNOWN, 100),
        (JobState.INTERRUPTED, JobSubstate.HELD, JobResult.UNKNOWN, 300),
        (JobState.INTERRUPTED, JobSubstate.SUSPENDED, JobResult.UNKNOWN, 500),
        (JobState.ENDED, JobSubstate.NONE, JobResult.SUCCESSFUL, 100),
        (JobState.ENDED, JobSubstate.NONE, JobResult.UNSUCCESSFUL, 500),
        (JobState.ABORTED, JobSubstate.NONE, JobResult.UNSUCCESSFUL, 700),
    ],
)
def test_the_severity_table(
    state: JobState, substate: JobSubstate, result: JobResult, severity: int
) -> None:
    assert severity_of(state, substate, result, removed=False) == severity
    assert severity_of(state, substate, result, removed=True) == 100, "a removal is routine"


def _at(job_id: str, state: JobState, at_ns: int) -> JobStatus:
    order = JobOrder(job_order_id=job_id, program=1, runs_planned=1)
    change = StateChange(at_ns, state, JobSubstate.NONE, "", MES)
    return JobStatus(order, state, JobSubstate.NONE, history=(change,))


def test_the_job_in_focus_is_the_executing_one_else_the_last_changed() -> None:
    running = _at("RUN", RUNNING, 10)
    assert job_in_focus([]) is None
    assert job_in_focus([running, _at("NEXT", NAS, 20)]) == running, "a job stored meanwhile"
    aborted = _at("B", JobState.ABORTED, 30)
    assert job_in_focus([_at("A", NAS, 10), aborted]) == aborted, "the last changed"
    interrupted = _at("INT", JobState.INTERRUPTED, 5)
    assert job_in_focus([_at("E", JobState.ENDED, 40), interrupted]) == interrupted
    tie = [_at("FIRST", NAS, 10), _at("SECOND", NAS, 10)]
    assert job_in_focus(tie) == tie[1], "between equal times the one stored later"


async def test_the_job_in_focus_is_shown_after_every_change_of_the_list() -> None:
    _, book, show, feed = _setup()
    async with _running(feed):
        assert show.focus == [None], "the first listing: an empty list, no state"
        await book.store("F")
        await _settle()
        await book.move("F", RUNNING, "running")
        await _settle()
        await book.store("NEXT")
        await _settle()
        await book.cancel("NEXT")
        await _settle()
        await book.cancel("F")
        await _settle()
    assert show.focus == [
        None,
        "F NotAllowedToStart",
        "F Running",
        "F Running",  # NEXT stored while F runs: F stays in focus
        "F Running",
        None,
    ]
