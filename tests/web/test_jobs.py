"""`/api/jobs`: operators create and steer job orders as themselves; the jobs service decides,
and its refusals and every malformed body come back naming the field."""

from __future__ import annotations

import pytest

from cell._jobtypes import (
    JobOrder,
    JobState,
    JobSubstate,
    Refusal,
    Transition,
    TransitionResult,
)
from cell._types import Actor
from tests.web.web_support import LINK_SINCE_ISO, LoggedIn, Services, job_status
from web._jobs import JOB_CONTROLS

JOB = {"id": "J7", "program": 3, "runs_planned": 5}


async def test_an_operator_creates_a_job_as_themselves(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.post("/api/jobs", {**JOB, "priority": 2, "name": "bracket"})

    assert response.status_code == 201
    assert response.headers["location"] == "/api/jobs/J7"
    body = response.json()
    assert body["id"] == "J7"
    assert body["transition"] == "Store"
    assert body["job"]["state"] == "NotAllowedToStart"
    assert body["job"]["substate"] is None
    (submit,) = services.jobs.changes
    actor, order, start = submit.args
    assert isinstance(actor, Actor)
    assert isinstance(order, JobOrder)
    assert (actor.service, actor.person) == ("web", "op1")
    # Which console and which login: the client address and a tag of the session.
    assert actor.terminal.startswith("127.0.0.1#")
    assert len(actor.terminal.split("#")[1]) == 12
    assert (order.job_order_id, order.program, order.runs_planned) == ("J7", 3, 5)
    assert (order.priority, order.name) == (2, "bracket")
    assert start is False


async def test_an_operator_creates_and_starts_a_job(operator: LoggedIn, services: Services) -> None:
    response = await operator.post("/api/jobs", {**JOB, "start": True})

    assert response.status_code == 201
    assert response.json()["transition"] == "StoreAndStart"
    assert response.json()["job"]["state"] == "AllowedToStart"
    assert response.json()["job"]["substate"] == "Waiting"
    assert services.jobs.changes[0].args[2] is True


async def test_an_operator_starts_a_stored_job(operator: LoggedIn, services: Services) -> None:
    await operator.post("/api/jobs", JOB)

    response = await operator.post("/api/jobs/J7/start", {"reason": "shift start"})

    assert response.status_code == 200
    assert response.json()["transition"] == "Start"
    assert response.json()["job"]["state"] == "AllowedToStart"
    control = services.jobs.called("control")[0]
    assert control.args[1:] == ("J7", Transition.START, "shift start")
    actor = control.args[0]
    assert isinstance(actor, Actor)
    assert actor.person == "op1"


@pytest.mark.parametrize(("segment", "transition", "_summary"), JOB_CONTROLS)
async def test_each_transition_route_relays_its_transition(
    operator: LoggedIn, services: Services, segment: str, transition: Transition, _summary: str
) -> None:
    await operator.take_seat()  # resuming needs it; the others do not mind
    await operator.post(f"/api/jobs/J1/{segment}")

    (control,) = services.jobs.called("control")
    assert control.args[1:] == ("J1", transition, "")


async def test_a_job_reads_with_iso_times_and_its_history(
    operator: LoggedIn, services: Services
) -> None:
    await operator.post("/api/jobs", {**JOB, "parameters": [{"key": "tool", "value": "T3"}]})
    await operator.post("/api/jobs/J7/start")

    response = await operator.get("/api/jobs/J7")

    assert response.status_code == 200
    body = response.json()
    assert {
        "id",
        "program",
        "runs_planned",
        "state",
        "substate",
        "runs_completed",
        "parts_good",
        "parts_bad",
        "result",
        "approval_id",
        "started_at",
        "ended_at",
        "history",
    } <= set(body)
    assert body["result"] == "unknown"
    assert body["started_at"] is None
    assert body["parameters"] == [{"key": "tool", "value": "T3", "unit": ""}]
    assert [entry["state"] for entry in body["history"]] == ["NotAllowedToStart", "AllowedToStart"]
    assert body["history"][1] == {
        "at": "2023-11-14T22:13:20Z",
        "state": "AllowedToStart",
        "substate": "Waiting",
        "reason": "Start",
        "by": {"service": "web", "person": "op1"},
    }


async def test_a_running_job_has_its_counts_and_start_time(
    viewer: LoggedIn, services: Services
) -> None:
    services.jobs.put(job_status("J1", JobState.RUNNING, runs_completed=4))

    body = (await viewer.get("/api/jobs/J1")).json()

    assert body["state"] == "Running"
    assert (body["runs_completed"], body["runs_planned"], body["parts_good"]) == (4, 10, 4)
    assert body["started_at"] == LINK_SINCE_ISO
    assert body["ended_at"] is None
    assert body["approval_id"] == "A0"


async def test_the_list_filters_by_state_and_hides_removed_jobs(
    operator: LoggedIn, services: Services
) -> None:
    services.jobs.put(job_status("J1", JobState.RUNNING))
    services.jobs.put(job_status("J2", JobState.INTERRUPTED, JobSubstate.SUSPENDED))
    services.jobs.put(job_status("J3", JobState.ENDED))
    await operator.post("/api/jobs/J3/clear")

    everything = (await operator.get("/api/jobs")).json()
    assert [job["id"] for job in everything] == ["J1", "J2"]
    assert "history" not in everything[0]
    stopped = (await operator.get("/api/jobs?state=Interrupted&state=Ended")).json()
    assert [(job["id"], job["substate"]) for job in stopped] == [("J2", "Suspended")]
    kept = (await operator.get("/api/jobs?removed=true&state=Ended")).json()
    assert [(job["id"], job["removed"]) for job in kept] == [("J3", True)]
    bad = await operator.get("/api/jobs?state=Paused")
    assert bad.status_code == 422
    assert bad.json()["field"] == "state.0"


async def test_an_unknown_job_is_404(viewer: LoggedIn) -> None:
    response = await viewer.get("/api/jobs/nope")

    assert response.status_code == 404
    assert response.json() == {"error": "no job order 'nope'"}


async def test_an_id_with_a_line_break_reaches_its_route_and_gets_its_documented_answer(
    operator: LoggedIn, services: Services
) -> None:
    # Starlette's `path` stops at a line break: the router used to answer a bare "Not Found".
    read = await operator.get("/api/jobs/J1%0A")
    assert read.status_code == 404
    assert read.json() == {"error": "no job order 'J1\\n'"}
    paused = await operator.post("/api/jobs/J1%0Ax/pause")
    (control,) = services.jobs.called("control")
    assert control.args[1] == "J1\nx"
    assert paused.status_code == 404 and paused.json()["refusal"] == "unknown_job_order_id"


@pytest.mark.parametrize(
    ("refusal", "status"),
    [
        (Refusal.UNKNOWN_JOB_ORDER_ID, 404),
        (Refusal.INVALID_STATE, 409),
        (Refusal.UNABLE_TO_ACCEPT, 409),
        (Refusal.INVALID_REQUEST, 422),
    ],
)
async def test_refusals_map_to_statuses_with_the_return_status(
    operator: LoggedIn,
    services: Services,
    monkeypatch: pytest.MonkeyPatch,
    refusal: Refusal,
    status: int,
) -> None:
    async def refuse(*_: object) -> TransitionResult:
        return TransitionResult(refusal, "the jobs service says no", "runs_planned")

    monkeypatch.setattr(services.jobs, "control", refuse)

    response = await operator.post("/api/jobs/J1/pause")

    assert response.status_code == status
    assert response.json() == {
        "error": "the jobs service says no",
        "field": "runs_planned",
        "refusal": refusal.value,
        "return_status": refusal.return_status,
    }


async def test_a_transition_the_state_does_not_allow_is_409(
    operator: LoggedIn, services: Services
) -> None:
    services.jobs.put(job_status("J1", JobState.ENDED))

    response = await operator.post("/api/jobs/J1/pause")

    assert response.status_code == 409
    assert response.json()["refusal"] == "invalid_state"
    assert response.json()["return_status"] == Refusal.INVALID_STATE.return_status
    assert response.json()["field"] is None


async def test_a_duplicate_id_names_the_id_field(operator: LoggedIn) -> None:
    assert (await operator.post("/api/jobs", JOB)).status_code == 201

    response = await operator.post("/api/jobs", JOB)

    assert response.status_code == 422
    assert response.json()["field"] == "id"


async def test_an_unknown_program_is_refused_by_the_jobs_service(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.post("/api/jobs", {**JOB, "program": 99})

    assert response.status_code == 422
    assert response.json() == {
        "error": "program 99 is not known",
        "field": "program",
        "refusal": "invalid_request",
        "return_status": Refusal.INVALID_REQUEST.return_status,
    }
    assert services.jobs.jobs == {}


MALFORMED = [
    pytest.param({"program": 3, "runs_planned": 5}, "id", id="missing id"),
    pytest.param({**JOB, "runs_planned": 0}, "runs_planned", id="runs 0"),
    pytest.param({**JOB, "runs_planned": -1}, "runs_planned", id="runs -1"),
    pytest.param({**JOB, "runs_planned": "three"}, "runs_planned", id="runs three"),
    pytest.param({**JOB, "runs_planned": "3"}, "runs_planned", id="runs as a string"),
    pytest.param({**JOB, "runs_planned": 2.5}, "runs_planned", id="runs 2.5"),
    pytest.param({**JOB, "runs_planned": True}, "runs_planned", id="runs true"),
    pytest.param({**JOB, "runs_planned": 10**9}, "runs_planned", id="runs too many"),
    pytest.param({**JOB, "id": "J" * 10_000}, "id", id="10 kB id"),
    pytest.param({**JOB, "id": ""}, "id", id="empty id"),
    pytest.param({**JOB, "id": "a\\b"}, "id", id="backslash in id"),
    pytest.param({**JOB, "id": "a b"}, "id", id="space in id"),
    pytest.param({**JOB, "program": 0}, "program", id="program 0"),
    pytest.param({**JOB, "program": 70_000}, "program", id="program too big"),
    pytest.param({**JOB, "priority": 40_000}, "priority", id="priority out of Int16"),
    pytest.param({**JOB, "name": "n" * 1000}, "name", id="huge name"),
    pytest.param({**JOB, "parameters": [{"key": "k"}]}, "parameters.0.value", id="half param"),
    pytest.param({**JOB, "colour": "red"}, "colour", id="unknown field"),
    pytest.param({**JOB, "person": "mallory"}, "person", id="a person in the body"),
    pytest.param({**JOB, "start": "yes"}, "start", id="start not a boolean"),
    pytest.param([JOB], None, id="a list, not an object"),
]


@pytest.mark.parametrize(("body", "field"), MALFORMED)
async def test_each_malformed_job_names_the_field_and_changes_nothing(
    operator: LoggedIn, services: Services, body: object, field: str | None
) -> None:
    response = await operator.post("/api/jobs", body)

    assert response.status_code == 422
    answer = response.json()
    assert set(answer) == {"error", "field"}
    assert answer["field"] == field
    if field is not None:
        assert field in answer["error"]
    # Never the input echoed back.
    assert len(answer["error"]) < 200
    assert services.jobs.calls == []


async def test_a_body_that_is_not_json_is_422(operator: LoggedIn, services: Services) -> None:
    response = await operator.client.post(
        "/api/jobs",
        content=b"{id: J1",
        headers={"X-CSRF-Token": operator.csrf, "Content-Type": "application/json"},
    )

    assert response.status_code == 422
    assert response.json() == {"error": "the body is not valid JSON", "field": None}
    assert services.jobs.calls == []


async def test_a_huge_body_is_refused_before_it_is_read(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.post("/api/jobs", {**JOB, "name": "n" * 100_000})

    assert response.status_code == 413
    assert "error" in response.json()
    assert services.jobs.calls == []


async def test_a_transition_reason_is_bounded(operator: LoggedIn, services: Services) -> None:
    response = await operator.post("/api/jobs/J1/abort", {"reason": "r" * 501})

    assert response.status_code == 422
    assert response.json()["field"] == "reason"
    assert services.jobs.calls == []


async def test_a_job_id_with_slashes_is_read_and_steered_like_any_other(
    operator: LoggedIn, services: Services
) -> None:
    # An MES numbers its orders "2026/12/001"; the console encodes the id as one path segment.
    created = await operator.post("/api/jobs", {**JOB, "id": "2026/12/001"})
    assert created.status_code == 201
    assert created.headers["location"] == "/api/jobs/2026%2F12%2F001"

    read = await operator.get("/api/jobs/2026%2F12%2F001")
    assert read.status_code == 200 and read.json()["id"] == "2026/12/001"
    started = await operator.post("/api/jobs/2026%2F12%2F001/start")
    assert started.status_code == 200 and started.json()["id"] == "2026/12/001"
    (control,) = services.jobs.called("control")
    assert control.args[1:] == ("2026/12/001", Transition.START, "")
