"""A seeded, bounded fuzzer of every method the MES server binds, against a real cell.

For each method (found by browsing: JobOrderControl's, JobOrderResults', the vendor Stop and
RequestFaultReset, and Acknowledge) and for the `mes` user and a viewer, one batch of
`CALLS_PER_BATCH` calls: each argument is, at random, a hostile value of any type (NULL, wrong
types, arrays, extremes, huge and non-UTF-8 strings, ExtensionObjects with random, missing, cut
or padded bodies) or a valid-shaped one bent at the edges (ids from a small pool, programs
such as "٣" or "99999", RunsPlanned of every integer width), and now and then an argument
too few or too many. A third of the calls are valid-shaped throughout, so they pass the argument
checks and reach the jobs service.

What an MES would notice is asserted, after every call and batch:
- no answer is BadUnexpectedError (a service fault, the call's status or an argument's);
- a refused call (any Bad status, or Uncertain, or a ReturnStatus without bit 0) changed
  nothing: JobOrderList, read by the client, is as before, and the mock PLC's journal has no
  new entry; a refusal that takes effect later is caught by a second look at the batch's end;
- a JobOrder whose encoding is broken (cut, padded, random, a length that lies) is never
  accepted, and the `mes` user is never answered BadUserAccessDenied by a method it may call
  (a client's encoding bug must not read as a permission problem);
- the server still answers on the same session after each batch (a read of ServerStatus);
- no service's log (<state>/logs/<service>.jsonl) holds a traceback.

The seed is printed; it is fixed for CI and `CELL_FUZZ_SEED` changes it (`CELL_FUZZ_CALLS`
the batch size). A failure names the seed, the method, the arguments and the answer.
"""

from __future__ import annotations

import asyncio
import os
import random
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio
from asyncua import Node, ua
from asyncua.ua.uaerrors import UaStatusCodeError

from tests.conftest import RunningCell
from tests.gateways.mes.fuzz_values import (
    Argument,
    FuzzValue,
    RawStrings,
    ValueMaker,
    raw_strings,
)
from tests.gateways.mes.mes_support import Mes, connect
from tests.mockplc_client import MockPlc

pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(300)]

SEED = int(os.environ.get("CELL_FUZZ_SEED", "1207"))
CALLS_PER_BATCH = int(os.environ.get("CELL_FUZZ_CALLS", "20"))
VIEWER_CALLS_PER_BATCH = max(CALLS_PER_BATCH // 3, 1)
VALID_SHARE = 0.35
# How long a refused call is given to show an effect it should not have, at a batch's end.
SETTLE_S = 0.4
USERS = {"mes": "mes-sim", "viewer": "viewer-sim"}
# What the `mes` role may call (gateways/mes/_users.py): never answered BadUserAccessDenied.
MES_MAY_CALL = frozenset(
    {
        "Store",
        "StoreAndStart",
        "Update",
        "Start",
        "RevokeStart",
        "Pause",
        "Resume",
        "Stop",
        "Abort",
        "Cancel",
        "Clear",
        "RequestJobResponseByJobOrderID",
        "RequestJobResponseByJobOrderState",
        "RequestFaultReset",
    }
)


@dataclass(frozen=True, slots=True)
class Target:
    """A method the server binds, on its object, with its declared inputs and outputs."""

    name: str
    owner: ua.NodeId
    method: ua.NodeId
    inputs: tuple[Argument, ...]
    has_return_status: bool


@dataclass
class Answer:
    """What one call came back with."""

    status: ua.StatusCode
    argument_results: list[ua.StatusCode] = field(default_factory=list)
    return_status: int | None = None
    service_fault: bool = False

    @property
    def accepted(self) -> bool:
        """Whether the call says it did what it was asked."""
        if not self.status.is_good():
            return False
        return self.return_status is None or bool(self.return_status & 1)

    @property
    def denied(self) -> bool:
        """Whether the answer says the caller may not call this."""
        return bool(self.status.value == ua.StatusCodes.BadUserAccessDenied)

    @property
    def undecided(self) -> bool:
        """An answer that says the outcome is not known yet (the effect may still come)."""
        return bool(self.status.value == ua.StatusCodes.BadTimeout)

    def codes(self) -> list[int]:
        """Every status code in the answer."""
        return [self.status.value, *(r.value for r in self.argument_results)]

    def __str__(self) -> str:
        name = self.status.name
        parts = [f"service fault {name}" if self.service_fault else name]
        if self.argument_results:
            parts.append("args " + ",".join(r.name for r in self.argument_results))
        if self.return_status is not None:
            parts.append(f"ReturnStatus {self.return_status:#x}")
        return " ".join(parts)


@pytest.fixture(scope="module")
def seed() -> int:
    """The run's seed, printed so a failure can be replayed with CELL_FUZZ_SEED."""
    print(f"\nMES method fuzzer: CELL_FUZZ_SEED={SEED}, {CALLS_PER_BATCH} calls per batch")
    return SEED


@pytest.fixture(scope="module")
def raw() -> Iterator[RawStrings]:
    """Raw string bytes (invalid UTF-8) swapped into the requests of this module's clients."""
    with raw_strings() as swaps:
        yield swaps


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def targets(shared_cell: RunningCell) -> AsyncIterator[list[Target]]:
    """Every method the server binds, found by browsing as `mes`."""
    async with connect(shared_cell) as mes:
        found: list[Target] = []
        supervisor = await mes.cell.get_child(
            f"{mes.ns['urn:cell-supervisor:opcua:cell']}:Supervisor"
        )
        for owner in (mes.control, mes.results, supervisor):
            for method in await owner.get_methods():
                found.append(await _target(method, owner.nodeid))
        # Acknowledge of AcknowledgeableConditionType, called on the cell object (no condition).
        acknowledge = mes.client.get_node(
            ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)
        )
        found.append(await _target(acknowledge, mes.cell.nodeid))
        yield found


async def _target(method: Node, owner: ua.NodeId) -> Target:
    name = (await method.read_browse_name()).Name
    inputs: list[Argument] = []
    outputs: list[Any] = []
    for child in await method.get_properties():
        browse = (await child.read_browse_name()).Name
        if browse == "InputArguments":
            inputs = [Argument(a.Name, a.DataType, a.ValueRank) for a in await child.read_value()]
        elif browse == "OutputArguments":
            outputs = list(await child.read_value())
    return Target(
        name=name,
        owner=owner,
        method=method.nodeid,
        inputs=tuple(inputs),
        has_return_status=any(o.Name == "ReturnStatus" for o in outputs),
    )


def _arguments(target: Target, maker: ValueMaker) -> list[FuzzValue]:
    rng = maker.rng
    all_valid = rng.random() < VALID_SHARE
    values = [
        maker.valid_shaped(a) if all_valid or rng.random() < 0.5 else maker.hostile()
        for a in target.inputs
    ]
    if not all_valid:
        bend = rng.random()
        if bend < 0.1 and values:
            values.pop(rng.randrange(len(values)))
        elif bend < 0.2:
            values.insert(rng.randrange(len(values) + 1), maker.hostile())
    return values


async def _call(mes: Mes, target: Target, values: list[FuzzValue]) -> Answer:
    request = ua.CallMethodRequest(
        ObjectId=target.owner,
        MethodId=target.method,
        InputArguments=[v.variant for v in values],
    )
    try:
        result = (await mes.client.uaclient.call([request]))[0]
    except UaStatusCodeError as err:
        return Answer(ua.StatusCode(err.code), service_fault=True)
    return_status = None
    if target.has_return_status:
        outputs = result.OutputArguments or []
        if outputs and isinstance(outputs[-1].Value, int):
            return_status = int(outputs[-1].Value)
    if not result.StatusCode.is_good() and not result.StatusCode.is_uncertain():
        return_status = None
    return Answer(result.StatusCode, list(result.InputArgumentResults or []), return_status)


async def _job_list(mes: Mes) -> str:
    """JobOrderList as the client reads it, in a form two reads compare by."""
    return repr(await mes.job_list())


async def _quiet_job_list(mes: Mes) -> str:
    """JobOrderList once an accepted call's effect has landed: two reads apart agree."""
    await asyncio.sleep(0.15)
    last = await _job_list(mes)
    for _ in range(20):
        await asyncio.sleep(0.05)
        now = await _job_list(mes)
        if now == last:
            return now
        last = now
    return last


def _tracebacks(cell: RunningCell) -> list[str]:
    logs = Path(cell.settings.state_dir) / "logs"
    found = []
    for path in sorted(logs.glob("*.jsonl")):
        for line in path.read_text(errors="replace").splitlines():
            if "Traceback" in line:
                found.append(f"{path.name}: {line[:600]}")
    return found


def _describe(target: Target, values: list[FuzzValue]) -> str:
    shown = ", ".join(
        f"{v.label} ({v.variant.VariantType.name}{'[]' if v.variant.is_array else ''})"
        for v in values
    )
    return f"{target.name}({shown})"


class ServerGone(Exception):
    """The server no longer answers a fresh client: no later batch can tell anything."""


@dataclass
class Tally:
    """What the batches found and how many calls they made."""

    findings: list[str] = field(default_factory=list)
    calls: int = 0
    accepted: int = 0
    tracebacks: set[str] = field(default_factory=set)


async def _batch(
    cell: RunningCell,
    mes: Mes,
    user: str,
    target: Target,
    calls: int,
    raw: RawStrings,
    tally: Tally,
) -> bool:
    """One batch on the user's session; False when the session was lost."""
    rng = random.Random(f"{SEED}:{user}:{target.name}")
    maker = ValueMaker(rng, raw)
    plc = MockPlc(cell.settings.mockplc_control, "127.0.0.1", cell.settings.plc_port)
    findings: list[str] = []
    answers: dict[str, int] = {}
    where = f"seed {SEED} {user} {target.name}"
    lost = False
    baseline = await _quiet_job_list(mes)
    journal_seen = len(await asyncio.to_thread(plc.journal))
    # The refused calls since JobOrderList was last read settled: a change shows after the
    # call that caused it, or a few calls later when it came late.
    refused: list[str] = []
    for number in range(calls):
        values = _arguments(target, maker)
        what = f"{where} #{number} {_describe(target, values)}"
        tally.calls += 1
        try:
            answer = await _call(mes, target, values)
            journal = await asyncio.to_thread(plc.journal)
            now = await _job_list(mes)
        except (TimeoutError, ConnectionError, OSError) as err:
            findings.append(f"{what}: the session was lost ({type(err).__name__}: {err})")
            lost = True
            break
        answers[str(answer)] = answers.get(str(answer), 0) + 1
        if ua.StatusCodes.BadUnexpectedError in answer.codes():
            findings.append(f"{what}: {answer}")
        if user != "mes" and answer.accepted:
            findings.append(f"{what}: a viewer's call was accepted: {answer}")
        if answer.accepted and any(v.malformed for v in values):
            findings.append(f"{what}: a JobOrder that does not decode was accepted: {answer}")
        if user == "mes" and target.name in MES_MAY_CALL and answer.denied:
            # The MES may call this: a refusal for lack of rights hides what was wrong.
            findings.append(f"{what}: the MES was answered {answer}")
        if answer.accepted or answer.undecided:
            tally.accepted += 1
            refused.clear()
            baseline = await _quiet_job_list(mes)
            journal_seen = len(await asyncio.to_thread(plc.journal))
            continue
        refused.append(f"{what}: {answer}")
        if now != baseline:
            findings.append(
                "JobOrderList changed after refused calls, the newest last:\n      "
                + "\n      ".join(refused[-3:])
            )
            baseline = await _quiet_job_list(mes)
            refused.clear()
        if len(journal) != journal_seen:
            findings.append(
                f"{what}: refused ({answer}) but the PLC executed {journal[journal_seen:]}"
            )
            journal_seen = len(journal)
    if not lost:
        try:
            late = await _after_batch(mes, baseline, where, SETTLE_S if user == "mes" else 0.0)
        except (TimeoutError, ConnectionError, OSError):
            late = []
        if late and refused:
            late.append("the refused calls since then:\n      " + "\n      ".join(refused[-3:]))
        findings += late
        gone = await _still_answers(mes, where)
        lost = bool(gone)
        findings += gone
    for line in _tracebacks(cell):
        if line not in tally.tracebacks:
            tally.tracebacks.add(line)
            findings.append(f"after {where}: {line}")
    print(f"  {user:6} {target.name:34} {dict(sorted(answers.items()))}")
    for finding in findings:
        print(f"    FINDING {finding[:2000]}")
    tally.findings += findings
    return not lost


async def _server_state(mes: Mes) -> Any:
    node = mes.client.get_node(ua.NodeId(ua.ObjectIds.Server_ServerStatus_State))
    return await node.read_value()


async def _after_batch(mes: Mes, baseline: str, where: str, settle_s: float) -> list[str]:
    """A refusal whose effect comes late shows here; and the session must still answer."""
    await asyncio.sleep(settle_s)
    if await _job_list(mes) != baseline:
        return [f"{where}: JobOrderList changed after the last accepted call"]
    return []


async def _still_answers(mes: Mes, where: str) -> list[str]:
    """The session answers a read of a known node, and the server says it runs."""
    try:
        state = await _server_state(mes)
    except Exception as err:  # any failure here is the finding
        return [f"{where}: no answer after the batch: {err!r}"]
    if state != ua.ServerState.Running:
        return [f"{where}: server state {state}"]
    return []


async def _user_run(
    cell: RunningCell, user: str, targets: list[Target], calls: int, raw: RawStrings, tally: Tally
) -> None:
    """Every target's batch as one user, on one session while it lasts."""
    remaining = list(targets)
    while remaining:
        try:
            async with asyncio.timeout(15):
                session = connect(cell, user=user, password=USERS[user])
                mes = await session.__aenter__()
        except Exception as err:  # the server is gone for the MES, whatever the cause
            raise ServerGone(f"{user}: a fresh client gets no session: {err!r}") from err
        try:
            while remaining:
                target = remaining.pop(0)
                if not await _batch(cell, mes, user, target, calls, raw, tally):
                    break
        finally:
            await session.__aexit__(None, None, None)


async def test_every_method_survives_hostile_arguments_as_mes_and_as_viewer(
    shared_cell: RunningCell, targets: list[Target], raw: RawStrings, seed: int
) -> None:
    names = {t.name for t in targets}
    assert {"Store", "StoreAndStart", "Update", "Start", "Cancel", "Clear", "Stop"} <= names
    assert {"RequestJobResponseByJobOrderID", "RequestFaultReset", "Acknowledge"} <= names
    print(f"  logs in {Path(shared_cell.settings.state_dir) / 'logs'}")
    started = time.monotonic()
    tally = Tally()
    try:
        await _user_run(shared_cell, "mes", targets, CALLS_PER_BATCH, raw, tally)
        await _user_run(shared_cell, "viewer", targets, VIEWER_CALLS_PER_BATCH, raw, tally)
    except ServerGone as gone:
        tally.findings.append(f"the MES server stopped answering: {gone}")
    took_s = time.monotonic() - started
    print(
        f"MES method fuzzer: {tally.calls} calls ({tally.accepted} accepted) on "
        f"{len(targets)} methods in {took_s:.1f} s"
    )
    assert not tally.findings, f"{len(tally.findings)} findings:\n" + "\n".join(
        f[:3000] for f in tally.findings[:40]
    )
