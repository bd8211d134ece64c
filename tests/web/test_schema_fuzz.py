"""Schemathesis against the OpenAPI schema a real `cell run --sim` serves: no server error and no
answer outside the schema, for an operator who may change things and a viewer who may not.

Every API route in the role table is one test per user: valid requests, then (where the route
takes anything that can be wrong) invalid ones, a few examples each and derandomised, so the run
is bounded and repeats exactly.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeAlias

import hypothesis
import pytest
import schemathesis
from hypothesis.strategies import SearchStrategy
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from cell._approvaltypes import Role
from tests.conftest import RunningCell
from web._roles import ROUTE_RULES, SIM_ROUTE_RULES, RouteRule

pytestmark = pytest.mark.timeout(60)

Operation: TypeAlias = schemathesis.APIOperation[Any, Any, Any, Any]
FuzzCase: TypeAlias = schemathesis.Case[Operation]

CHECKS = [
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
    content_type_conformance,
]

# Bounded and repeatable: a few examples per operation and mode, the same ones on every run, and
# no example database carried from one run to the next.
FUZZ_SETTINGS = hypothesis.settings(
    max_examples=5,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(hypothesis.HealthCheck),
)
REQUEST_TIMEOUT_S = 10.0

NOT_FUZZED = {
    # Logging in again would trip the login rate limit (and lock the sim accounts) on wrong
    # passwords, and logging out would end the session the test itself runs in.
    ("POST", "/api/session"),
    ("DELETE", "/api/session"),
    # Server-Sent Events: the stream never ends, so a call would only wait for its timeout.
    ("GET", "/api/events"),
}
# Pages answer HTML and are not in the schema; every other route is, with its row here. The
# console under test is simulated, so the drills page's routes are there too.
FUZZED = [
    rule
    for rule in (*ROUTE_RULES, *SIM_ROUTE_RULES)
    if not rule.page and (rule.method, rule.path) not in NOT_FUZZED
]


@dataclass(frozen=True, slots=True)
class ConsoleLogin:
    """A session on the console, as every generated request carries it."""

    username: str
    roles: frozenset[Role]
    cookies: dict[str, str]
    headers: dict[str, str]


def _log_in(cell: RunningCell, username: str, password: str) -> Iterator[ConsoleLogin]:
    client = cell.client(username, password)
    try:
        roles = frozenset(Role(name) for name in client.get("/api/session").json()["roles"])
        yield ConsoleLogin(
            username,
            roles,
            cookies={"cell_session": client.cookies["cell_session"]},
            headers={"X-CSRF-Token": client.headers["X-CSRF-Token"]},
        )
    finally:
        client.close()


@pytest.fixture(scope="module")
def operator_login(shared_cell: RunningCell) -> Iterator[ConsoleLogin]:
    """The sim operator op1: creates and drives jobs, signs approvals, takes the seat."""
    yield from _log_in(shared_cell, "op1", "op1-sim")


@pytest.fixture(scope="module")
def viewer_login(shared_cell: RunningCell) -> Iterator[ConsoleLogin]:
    """The sim viewer: reads everything, changes nothing."""
    yield from _log_in(shared_cell, "viewer", "viewer-sim")


@pytest.fixture(scope="module")
def console_schema(shared_cell: RunningCell) -> schemathesis.BaseSchema:
    """The schema the running console serves at /openapi.json, aimed at that console."""
    schema = schemathesis.openapi.from_url(f"{shared_cell.base_url}/openapi.json")
    schema.config.update(base_url=shared_cell.base_url)
    return schema


def _fuzz(
    schema: schemathesis.BaseSchema,
    rule: RouteRule,
    login: ConsoleLogin,
    also: Callable[[FuzzCase, schemathesis.Response], None],
) -> None:
    operation = schema[rule.path][rule.method]
    for mode in (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE):
        cases: SearchStrategy[FuzzCase] = operation.as_strategy(
            mode, headers=login.headers, cookies=login.cookies
        )

        @FUZZ_SETTINGS
        @hypothesis.given(case=cases)
        def run(case: FuzzCase) -> None:
            response = case.call_and_validate(checks=CHECKS, timeout=REQUEST_TIMEOUT_S)
            # The session holds for the whole run; else every later answer is a documented 401.
            assert response.status_code != 401, (case.method, case.path, response.text)
            also(case, response)

        try:
            run()
        except hypothesis.errors.Unsatisfiable:
            # Some routes take nothing that can be wrong (no input, or a free-form id in the
            # path); a valid request must always be possible.
            if mode is schemathesis.GenerationMode.POSITIVE:
                raise


def _nothing_more(case: FuzzCase, response: schemathesis.Response) -> None:
    """An operator may be refused or allowed anything, as long as the answer is documented."""


@pytest.mark.parametrize("rule", FUZZED, ids=lambda rule: f"{rule.method} {rule.path}")
def test_an_operator_gets_no_server_error_and_only_documented_answers(
    console_schema: schemathesis.BaseSchema, operator_login: ConsoleLogin, rule: RouteRule
) -> None:
    _fuzz(console_schema, rule, operator_login, _nothing_more)


@pytest.mark.parametrize("rule", FUZZED, ids=lambda rule: f"{rule.method} {rule.path}")
def test_a_viewer_gets_only_documented_answers_and_changes_nothing(
    console_schema: schemathesis.BaseSchema, viewer_login: ConsoleLogin, rule: RouteRule
) -> None:
    def refused_unless_allowed(case: FuzzCase, response: schemathesis.Response) -> None:
        if rule.allows(viewer_login.roles):
            return
        # The role check refuses; only a body that is not JSON at all is refused before it,
        # because FastAPI reads the body before any check runs.
        assert response.status_code in (403, 422), (case.method, case.path, response.text)
        if response.status_code == 422:
            assert response.json()["error"] == "the body is not valid JSON", response.text

    _fuzz(console_schema, rule, viewer_login, refused_unless_allowed)


def test_every_route_in_the_schema_is_fuzzed_or_named_as_not(
    console_schema: schemathesis.BaseSchema,
) -> None:
    paths: dict[str, dict[str, object]] = console_schema.raw_schema["paths"]
    served = {(method.upper(), path) for path, item in paths.items() for method in item}
    assert served == {(rule.method, rule.path) for rule in FUZZED} | NOT_FUZZED
