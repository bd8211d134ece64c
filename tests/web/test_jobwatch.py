"""The job in `/api/status`: the running job, else an interrupted one, else the next to run,
polled about once a second; null while there is none or the jobs service is down."""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest
from fastapi import FastAPI

from cell._jobtypes import JobState, JobSubstate
from tests.web.web_support import LoggedIn, Services, job_status
from web._console import console_of
from web._jobwatch import current_job


def test_the_current_job_is_the_running_one_first() -> None:
    running = job_status("R", JobState.RUNNING)
    held = job_status("H", JobState.INTERRUPTED, JobSubstate.HELD)
    ready = job_status("Y", JobState.ALLOWED_TO_START, JobSubstate.READY)
    waiting_urgent = job_status("W", JobState.ALLOWED_TO_START, JobSubstate.WAITING, priority=9)
    done = job_status("E", JobState.ENDED)

    assert current_job([done, ready, held, running]) is running
    assert current_job([done, ready, held]) is held
    assert current_job([waiting_urgent, ready]) is ready
    assert current_job([done, job_status("N", JobState.NOT_ALLOWED_TO_START)]) is None
    assert current_job([]) is None


@pytest.fixture
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    async with app.router.lifespan_context(app):
        yield


async def _next_poll(services: Services, seconds: float = 1.0) -> None:
    polls = len(services.jobs.called("list"))
    # Advancing the fake clock runs the woken poller before it returns.
    await services.clock.advance(seconds)
    assert len(services.jobs.called("list")) > polls


@pytest.mark.usefixtures("lifespan")
async def test_status_shows_the_current_job_and_follows_it(
    viewer: LoggedIn, services: Services, app: FastAPI
) -> None:
    services.jobs.put(job_status("J1", JobState.RUNNING, runs_completed=4))
    await _next_poll(services)

    body = (await viewer.get("/api/status")).json()
    assert body["job"] == {
        "id": "J1",
        "state": "Running",
        "substate": None,
        "runs_completed": 4,
        "runs_planned": 10,
        "program": 3,
        "parts_good": 4,
        "parts_bad": 0,
    }
    # The event stream's copy moves with it.
    assert '"id":"J1"' in console_of(app).hub.status_json

    services.jobs.put(job_status("J1", JobState.INTERRUPTED, JobSubstate.SUSPENDED))
    await _next_poll(services)
    assert (await viewer.get("/api/status")).json()["job"]["substate"] == "Suspended"


@pytest.mark.usefixtures("lifespan")
async def test_the_jobs_service_is_asked_at_most_once_a_second(
    viewer: LoggedIn, services: Services
) -> None:
    await _next_poll(services)
    polls = len(services.jobs.called("list"))

    for _ in range(5):
        await viewer.get("/api/status")
    await services.clock.advance(0.5)

    assert len(services.jobs.called("list")) == polls


@pytest.mark.usefixtures("lifespan")
async def test_no_job_while_the_jobs_service_is_down(viewer: LoggedIn, services: Services) -> None:
    services.jobs.put(job_status("J1", JobState.RUNNING))
    await _next_poll(services)
    assert (await viewer.get("/api/status")).json()["job"] is not None

    services.jobs.down = True
    await _next_poll(services)

    # Unknown, not the job it last saw: that one may have stopped since.
    assert (await viewer.get("/api/status")).json()["job"] is None
