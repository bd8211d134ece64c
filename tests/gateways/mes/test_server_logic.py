"""The MES server's call path on an injected clock: a jobs service that does not answer within
the client's request timeout gets an UNCERTAIN answer, and the request goes on (bounded) in the
background; a Store stored after all is withdrawn."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import types
from pathlib import Path
from typing import Any

import pytest
from asyncua import ua

from cell import (
    Actor,
    CellMode,
    CellStatus,
    FakeClock,
    JobOrder,
    JobStatus,
    RobotMode,
    SafetySnapshot,
    Settings,
    Transition,
    TransitionResult,
)
from cell._jobtypes import Refusal
from gateways.mes import _server as server_module
from gateways.mes._cellstate import item_state_of, operation_mode_of
from gateways.mes._server import MesServer

RS_OK, RS_INVALID_STATE, RS_UNABLE, RS_LATE = 1, 1 << 3, 1 << 4, 1 << 33


class _Jobs:
    """A jobs service that answers with `answer`, or not at all until `release` is set."""

    def __init__(self, answer: TransitionResult, stuck: bool = False) -> None:
        self.answer = answer
        self.stuck = stuck
        self.release = asyncio.Event()
        self.calls: list[tuple[Actor, JobOrder, bool]] = []
        self.controls: list[tuple[Actor, str, Transition, str]] = []

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        self.calls.append((actor, order, start))
        if self.stuck:
            await self.release.wait()
        return self.answer

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        return self.answer

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str
    ) -> TransitionResult:
        self.controls.append((actor, job_order_id, transition, reason))
        return self.answer

    async def list(self) -> list[JobStatus]:
        return []

    async def results(self, job_order_id: str) -> JobStatus | None:
        return None


class _StuckControls(_Jobs):
    """A jobs service that never answers a transition."""

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str
    ) -> TransitionResult:
        await asyncio.Event().wait()
        raise AssertionError("never answered")


class _Nobody:
    async def stop(self, actor: Actor, reason: str) -> Any:
        raise AssertionError("not called")

    async def login(self, *args: Any) -> Any:
        raise AssertionError("not called")

    async def logout(self, token: str) -> None:
        raise AssertionError("not called")


def _order(job_id: str = "J-1") -> Any:
    """What asyncua hands the method: an ISA95JobOrderDataType (read by attribute)."""
    runs = types.SimpleNamespace(
        ID="RunsPlanned", Value=ua.Variant(3, ua.VariantType.UInt32), EngineeringUnits=None
    )
    return types.SimpleNamespace(
        JobOrderID=job_id,
        Description=None,
        WorkMasterID=[types.SimpleNamespace(ID="2")],
        JobOrderParameters=[runs],
        Priority=None,
        StartTime=None,
        EndTime=None,
    )


def _server(jobs: _Jobs, clock: FakeClock) -> MesServer:
    return MesServer(Settings(sim=True), jobs, _Nobody(), clock, Path("."), identity=_Nobody())


def _bits(answer: Any) -> int:
    outputs = answer if isinstance(answer, list) else answer.OutputArguments
    return int(outputs[-1].Value)


async def test_a_prompt_answer_is_good_with_bit_0_and_maps_the_order() -> None:
    jobs = _Jobs(TransitionResult(Refusal.NONE))
    answer = await _server(jobs, FakeClock())._submit(_order(), [], start=True)
    assert isinstance(answer, list) and _bits(answer) == RS_OK
    actor, order, start = jobs.calls[0]
    assert (order.job_order_id, order.program, order.runs_planned, start) == ("J-1", 2, 3, True)
    assert actor.service == "gateways.mes"


async def test_a_refusal_is_uncertain_with_its_bits() -> None:
    jobs = _Jobs(TransitionResult(Refusal.INVALID_STATE, "not now"))
    answer = await _server(jobs, FakeClock())._control_handler(Transition.PAUSE)("J-1", [])
    assert answer.StatusCode.name == "Uncertain"
    assert _bits(answer) == RS_INVALID_STATE


async def test_an_order_the_wire_cannot_map_is_an_invalid_request_without_a_call() -> None:
    jobs = _Jobs(TransitionResult(Refusal.NONE))
    order = _order()
    order.WorkMasterID = [types.SimpleNamespace(ID="two")]
    answer = await _server(jobs, FakeClock())._submit(order, [], start=False)
    assert _bits(answer) == 1 << 32 and not jobs.calls


def test_the_wait_is_the_clients_request_timeout_less_a_margin() -> None:
    assert server_module.answer_wait_s(4.0) == 3.0  # asyncua's client: 4 s
    assert server_module.answer_wait_s(60.0) == server_module.ANSWER_WAIT_MAX_S
    assert server_module.answer_wait_s(0.2) == pytest.approx(0.15)
    assert server_module.answer_wait_s(0) == server_module.ANSWER_WAIT_DEFAULT_S


async def test_a_stuck_jobs_service_gets_unable_to_accept_and_a_late_store_is_withdrawn(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    jobs = _Jobs(TransitionResult(Refusal.NONE), stuck=True)
    server = _server(jobs, clock)
    call = asyncio.ensure_future(server._submit(_order(), [], start=False))
    await clock.advance(0)  # the call is under way, its timer set (no hint: the default wait)
    await clock.advance(server_module.ANSWER_WAIT_DEFAULT_S / 2)
    assert not call.done()
    await clock.advance(server_module.ANSWER_WAIT_DEFAULT_S / 2)
    answer = await asyncio.wait_for(call, 1)
    assert answer.StatusCode.name == "Uncertain"
    assert _bits(answer) == RS_UNABLE, "a Store not answered in time: the spec's bit alone"
    # The jobs service stores it after all: the gateway cancels it as the same actor.
    with caplog.at_level(logging.INFO, logger="gateways.mes._jobmethods"):
        jobs.release.set()
        for _ in range(10):
            await asyncio.sleep(0)
    [(actor, job_id, transition, reason)] = jobs.controls
    assert (job_id, transition) == ("J-1", Transition.CANCEL)
    assert actor == jobs.calls[0][0]
    assert "unable to accept" in reason
    assert any("cancelled" in r.getMessage() for r in caplog.records)
    await server.stop()


async def test_a_transition_not_answered_in_time_may_still_take_effect() -> None:
    clock = FakeClock()
    server = _server(_StuckControls(TransitionResult(Refusal.NONE)), clock)
    call = asyncio.ensure_future(server._control_handler(Transition.PAUSE)("J-1", []))
    await clock.advance(0)
    await clock.advance(server_module.ANSWER_WAIT_DEFAULT_S)
    answer = await asyncio.wait_for(call, 1)
    assert _bits(answer) == RS_UNABLE | RS_LATE
    await server.stop()


async def test_a_late_call_is_given_up_after_its_bound(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    server = _server(_Jobs(TransitionResult(Refusal.NONE), stuck=True), clock)
    call = asyncio.ensure_future(server._submit(_order(), [], start=False))
    await clock.advance(0)
    await clock.advance(server_module.ANSWER_WAIT_DEFAULT_S)
    await call
    await clock.advance(0)
    with caplog.at_level(logging.WARNING, logger="gateways.mes._server"):
        await clock.advance(server_module.LATE_ANSWER_S)
        for _ in range(10):
            await asyncio.sleep(0)
    assert any("given up" in r.getMessage() for r in caplog.records)
    assert not server._late


async def test_too_many_unanswered_calls_are_refused_at_once() -> None:
    clock = FakeClock()
    jobs = _Jobs(TransitionResult(Refusal.NONE), stuck=True)
    server = _server(jobs, clock)
    calls = [
        asyncio.ensure_future(server._submit(_order(f"J-{i}"), [], start=False))
        for i in range(server_module.LATE_CALLS_MAX)
    ]
    await clock.advance(0)
    await clock.advance(server_module.ANSWER_WAIT_DEFAULT_S)
    await asyncio.gather(*calls)
    answer = await server._submit(_order("J-more"), [], start=False)
    assert _bits(answer) == RS_UNABLE
    assert len(jobs.calls) == server_module.LATE_CALLS_MAX, "the extra call never left"
    await server.stop()


def _status(**changes: Any) -> CellStatus:
    ready = dataclasses.replace(CellStatus.unknown(), link_up=True, robot_mode=RobotMode.IDLE)
    return dataclasses.replace(ready, **changes)


def _safety(ok: bool) -> SafetySnapshot:
    unknown = SafetySnapshot.unknown("test")
    return dataclasses.replace(unknown, ok=ok, reasons=() if ok else unknown.reasons)


def test_machinery_item_state_follows_the_cell() -> None:
    assert item_state_of(CellStatus.unknown(), _safety(True)) == "NotAvailable"
    assert item_state_of(_status(), _safety(False)) == "OutOfService"
    assert item_state_of(_status(faulted=True), _safety(True)) == "OutOfService"
    assert item_state_of(_status(), _safety(True)) == "NotExecuting"
    assert item_state_of(_status(program_running=True), _safety(True)) == "Executing"
    assert operation_mode_of(CellMode.AUTO) == "Processing"
    assert operation_mode_of(CellMode.T1) == "Setup"
    assert operation_mode_of(CellMode.UNKNOWN) == "None"
