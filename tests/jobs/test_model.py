"""Validation names the field it refuses, for everything an MES or a form could send."""

from __future__ import annotations

import dataclasses

import pytest

from cell import Actor
from cell._jobtypes import JobOrder, JobParameter, Refusal
from jobs import order_problems, validate_order
from jobs._model import validate_actor, validate_reason, via_for

PROGRAMS = {1: "pick-and-place", 2: "palletize", 3: "machine-tend"}
NOW = 1_700_000_000 * 10**9
GOOD = JobOrder(job_order_id="PO-2024/0001", program=2, runs_planned=10, name="brackets")


def _check(order: object) -> tuple[Refusal, str, str]:
    result = validate_order(order, PROGRAMS, NOW)
    return result.refusal, result.field_name, result.detail


def test_a_good_order_passes() -> None:
    assert validate_order(GOOD, PROGRAMS, NOW).ok
    assert order_problems(GOOD, PROGRAMS, NOW) == []


BAD = [
    ({"job_order_id": ""}, "job_order_id", "required"),
    ({"job_order_id": "x" * 65}, "job_order_id", "at most 64"),
    # Text limits count UTF-8 bytes: 33 "é" are 66 bytes, 51 "😀" are 204.
    ({"job_order_id": "é" * 33}, "job_order_id", "66 bytes of UTF-8; at most 64"),
    # One id, one spelling: NFC only, and no look-alikes of another script mixed in.
    ({"job_order_id": "MES-e\u0301"}, "job_order_id", "NFC"),
    ({"job_order_id": "\u041cES-1"}, "job_order_id", "mixes scripts (cyrillic, latin)"),
    ({"name": "😀" * 51}, "name", "204 bytes of UTF-8; at most 200"),
    ({"job_order_id": "J\x07-1"}, "job_order_id", "U+0007"),
    ({"job_order_id": "J\t1"}, "job_order_id", "control character"),
    ({"job_order_id": "J\u200b1"}, "job_order_id", "printable"),
    ({"job_order_id": " J-1"}, "job_order_id", "space"),
    ({"job_order_id": 17}, "job_order_id", "text"),
    (
        {"program": 9},
        "program",
        "program 9 is not one of the cell's programs (1 pick-and-place, 2 palletize, "
        "3 machine-tend)",
    ),
    ({"program": 0}, "program", "outside"),
    ({"program": "2"}, "program", "integer"),
    ({"program": True}, "program", "integer"),
    ({"runs_planned": 0}, "runs_planned", "outside 1..100000"),
    ({"runs_planned": -5}, "runs_planned", "outside"),
    ({"runs_planned": 100_001}, "runs_planned", "outside"),
    ({"runs_planned": 2.5}, "runs_planned", "integer"),
    ({"runs_planned": None}, "runs_planned", "integer"),
    ({"priority": 40_000}, "priority", "outside -32768..32767"),
    ({"priority": -40_000}, "priority", "outside"),
    ({"name": "n" * 201}, "name", "at most 200"),
    ({"name": "bracket\u202eevil"}, "name", "U+202E"),
    ({"name": b"bytes"}, "name", "text"),
    ({"start_time_ns": -1}, "start_time_ns", "outside"),
    ({"start_time_ns": NOW + 100, "end_time_ns": NOW + 50}, "end_time_ns", "after start"),
    ({"end_time_ns": NOW - 1}, "end_time_ns", "already passed"),
    ({"parameters": "speed=5"}, "parameters", "list"),
    (
        {"parameters": tuple(JobParameter(f"k{i}", "v") for i in range(33))},
        "parameters",
        "at most 32",
    ),
    ({"parameters": (JobParameter("", "v"),)}, "parameters[0].key", "required"),
    ({"parameters": (JobParameter("k" * 257, "v"),)}, "parameters[0].key", "at most 256"),
    ({"parameters": (JobParameter("k", "v" * 257),)}, "parameters[0].value", "at most 256"),
    ({"parameters": (JobParameter("k", "ж" * 129),)}, "parameters[0].value", "at most 256"),
    ({"parameters": (JobParameter("k", "a\nb"),)}, "parameters[0].value", "U+000A"),
    ({"parameters": (JobParameter("k", "v", "u" * 300),)}, "parameters[0].unit", "at most"),
    (
        {"parameters": (JobParameter("speed", "5"), JobParameter("speed", "6"))},
        "parameters[1].key",
        "repeats parameters[0].key",
    ),
    ({"parameters": ({"key": "speed"},)}, "parameters[0]", "JobParameter"),
]


@pytest.mark.parametrize(("changes", "field_name", "words"), BAD, ids=[b[1] for b in BAD])
def test_each_bad_field_is_refused_by_name(
    changes: dict[str, object], field_name: str, words: str
) -> None:
    refusal, named, detail = _check(dataclasses.replace(GOOD, **changes))  # type: ignore[arg-type]
    assert refusal is Refusal.INVALID_REQUEST
    assert named == field_name
    assert words in detail


def test_not_an_order_at_all() -> None:
    assert _check({"job_order_id": "J-1"})[:2] == (Refusal.INVALID_REQUEST, "order")


def test_every_problem_is_listed_not_only_the_first() -> None:
    bad = dataclasses.replace(GOOD, job_order_id="", program=99, runs_planned=0, name="x" * 300)
    fields = [p.field_name for p in order_problems(bad, PROGRAMS, NOW)]
    assert fields == ["job_order_id", "program", "runs_planned", "name"]


def test_limits_at_the_edges_are_accepted() -> None:
    edge = dataclasses.replace(
        GOOD,
        job_order_id="x" * 64,
        runs_planned=100_000,
        priority=-32_768,
        name="n" * 200,
        parameters=tuple(JobParameter(f"k{i}", "v" * 256) for i in range(32)),
        start_time_ns=NOW + 1,
        end_time_ns=NOW + 2,
    )
    assert validate_order(edge, PROGRAMS, NOW).ok


@pytest.mark.parametrize(
    ("actor", "field_name"),
    [
        (Actor(service="web", person=""), "actor.person"),
        (Actor(service="alarms", person="olga"), "actor.service"),
        (Actor(service="web", person="olga\x00"), "actor.person"),
        ("olga", "actor"),
    ],
)
def test_a_request_must_say_who_asks_and_through_what(actor: object, field_name: str) -> None:
    result = validate_actor(actor)
    assert (result.refusal, result.field_name) == (Refusal.INVALID_REQUEST, field_name)


def test_relays_map_onto_the_approval_desks_via() -> None:
    assert validate_actor(Actor(service="gateways.mes", person="mes")).ok
    assert via_for(Actor(service="gateways.mes", person="mes")) == "mes"
    assert via_for(Actor(service="web", person="olga")) == "web"
    assert via_for(Actor(service="cli", person="root")) == "cli"


def test_a_reason_is_bounded_text() -> None:
    assert validate_reason("jam at the feeder").ok
    assert validate_reason("r" * 501).field_name == "reason"
