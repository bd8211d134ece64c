"""The job the status page shows, and the job list the jobs page shows: polled from the jobs
service twice a second, once per console process."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Iterable

from cell._clock import Clock
from cell._errors import CapabilityError
from cell._feed import Feed
from cell._jobtypes import JobState, JobStatus, JobSubstate
from web._jobmodels import job_summary_out
from web._ports import JobOrdersPort

log = logging.getLogger(__name__)

POLL_PERIOD_S = 0.5
ANSWER_TIMEOUT_S = 2.0

# Which job is "current": the running one, else one interrupted, else the next one to run.
_STATE_RANK = {JobState.RUNNING: 0, JobState.INTERRUPTED: 1, JobState.ALLOWED_TO_START: 2}
_SUBSTATE_RANK = {JobSubstate.READY: 0}


def jobs_json(jobs: Iterable[JobStatus]) -> str:
    """The job list as `GET /api/jobs` answers it (jobs not removed)."""
    return "[" + ",".join(job_summary_out(j).model_dump_json() for j in jobs if not j.removed) + "]"


def current_job(jobs: Iterable[JobStatus]) -> JobStatus | None:
    """The job the cell is on, or would be on next; None when every job is idle or done."""
    candidates = [job for job in jobs if job.state in _STATE_RANK and not job.removed]
    if not candidates:
        return None
    return min(
        candidates,
        key=lambda job: (
            _STATE_RANK[job.state],
            _SUBSTATE_RANK.get(job.substate, 1),
            -job.order.priority,
            job.order.job_order_id,
        ),
    )


class CurrentJobWatch:
    """Polls `JobOrders.list()` and publishes the current job into a feed when it changes.

    Polling keeps the web independent of a job subscription; twice a second is enough for a
    status page and costs one small call. While the jobs service cannot be reached the feed says
    None, never a job that may have moved on.
    """

    def __init__(
        self,
        jobs: JobOrdersPort,
        feed: Feed[JobStatus | None],
        clock: Clock,
        period_s: float = POLL_PERIOD_S,
    ) -> None:
        if period_s <= 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self._jobs = jobs
        self._feed = feed
        self._clock = clock
        self._period_s = period_s
        self._failing = False
        # Told every list read, for the `jobs` event (set by the app).
        self.on_list: Callable[[list[JobStatus]], None] | None = None

    async def run(self) -> None:
        """Poll until cancelled."""
        while True:
            await self.poll_once()
            await self._clock.sleep(self._period_s)

    async def poll_once(self) -> None:
        """Ask once and publish what changed."""
        try:
            async with asyncio.timeout(ANSWER_TIMEOUT_S):
                jobs = await self._jobs.list()
        except (CapabilityError, TimeoutError) as err:
            if not self._failing:
                log.warning("job orders unavailable, the status shows no job: %s", err or "timeout")
                self._failing = True
            job = None
        else:
            if self._failing:
                log.info("job orders available again")
                self._failing = False
            job = current_job(jobs)
            if self.on_list is not None:
                self.on_list(jobs)
        if job != self._feed.latest:
            await self._feed.publish(job)
