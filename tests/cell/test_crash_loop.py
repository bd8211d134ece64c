"""SIGKILL of the approval, jobs and gateway processes at random points during approvals.

Whatever dies when, an approval never executes twice, no program is selected or started without
an approval a person signed, and the ledger verifies. Fifty kills, each at a random moment of a
job's way from request to running. The mock PLC's own journal of what it executed is the evidence
from the other side: every command it took from the supervisor is in the ledger by its CMD_SEQ.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import signal
import time
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import capnp
import pytest

from cell import CapabilityError, Settings, schema
from cell._approvalcaps import ApprovalDeskClient
from cell._approvaltypes import Signature
from cell._jobcaps import JobOrdersClient
from cell._jobtypes import JobOrder, JobState, Transition
from cell._launcher import Launcher
from cell.audit import LedgerRecord, ledger_paths, search, verify
from tests.cell_flow import cross_check, supervisor_commands
from tests.identity_support import logged_in
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(600)

KILLS = 50
VICTIMS = ("cell.approval", "jobs", "gateways.plc")
_WAITING = (JobState.NOT_ALLOWED_TO_START, JobState.ALLOWED_TO_START)
T = TypeVar("T")


class _Holder:
    """Holds one capability of a row the way its service would, regranting after a revocation."""

    def __init__(
        self, launcher: Launcher, holder: str, capability: str, facade: Callable[[Any], T]
    ) -> None:
        self._launcher, self._holder, self._capability = launcher, holder, capability
        self._facade = facade
        self.client: Any = None

    async def refresh(self) -> None:
        await self._launcher.wait_up(dict(_ISSUERS)[self._capability], 30)
        wrapper = await self._launcher._wrap_grant(self._holder, self._capability)
        self.client = self._facade(
            schema.CAPABILITY_INTERFACES[self._capability]._new_client(wrapper)
        )

    async def call(self, use: Callable[[Any], Awaitable[T]], timeout_s: float = 20.0) -> T:
        """Call through the capability, regranting and retrying while its issuer restarts.

        Only idempotent or refusable calls go through here (list, pending, sign, abort): a retry
        after a lost answer is answered as "not pending" / "invalid state", never done twice.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self.client is None:
                    await self.refresh()
                return await use(self.client)
            except CapabilityError:
                if time.monotonic() > deadline:
                    raise
                self.client = None
                await asyncio.sleep(0.05)


_ISSUERS = (("approvalDesk", "cell.approval"), ("jobOrders", "jobs"))


@pytest.fixture
async def fast_restarting_launcher(sim_settings: Settings) -> AsyncIterator[Launcher]:
    """A launcher whose restart backoff stays short, so fifty kills fit in a couple of minutes."""
    async with (
        capnp.kj_loop(),
        Launcher(sim_settings, backoff_first_s=0.1, backoff_max_s=0.4) as launcher,
    ):
        yield launcher


async def test_sigkill_at_random_points_never_executes_an_approval_twice(
    fast_restarting_launcher: Launcher, sim_settings: Settings
) -> None:
    launcher = fast_restarting_launcher
    rng = random.Random(20261212)
    desk = _Holder(launcher, "web", "approvalDesk", ApprovalDeskClient)
    jobs = _Holder(launcher, "web", "jobOrders", JobOrdersClient)
    requester = await logged_in(launcher, terminal="crash-loop")
    victims_killed: Counter[str] = Counter()

    for round_no in range(KILLS):
        job_id = f"crash-{round_no}"
        order = JobOrder(job_order_id=job_id, program=1, runs_planned=1)
        submitted = await jobs.call(lambda j, o=order: j.submit(requester, o, True))
        assert submitted.ok or "exists" in submitted.detail, submitted
        victim = VICTIMS[round_no % len(VICTIMS)]
        killer = asyncio.ensure_future(_kill_after(launcher, victim, rng.uniform(0.0, 2.0)))
        # Sign this job's request as the second operator as soon as it shows up, until the
        # kill is over and the job is past its approval (or 3 s have gone by).
        deadline = time.monotonic() + 3.0
        while True:
            pending = await desk.call(lambda d: d.pending())
            for record in pending:
                if record.request.job_order_id == job_id:
                    await desk.call(
                        lambda d, r=record: d.sign(
                            r.approval_id, Signature("op2", "op2-sim", "approve")
                        )
                    )
            if killer.done() and (
                time.monotonic() > deadline or await _past_approval(jobs, job_id)
            ):
                break
            await asyncio.sleep(0.05)
        victims_killed[await killer] += 1
        # Leave the cell free for the next round, whatever state the job is in.
        await jobs.call(lambda j, i=job_id: j.control(requester, i, Transition.ABORT, "crash loop"))

    assert sum(victims_killed.values()) == KILLS
    mock = MockPlc(sim_settings.mockplc_control, "127.0.0.1", sim_settings.plc_port)
    records, journal, problems = await _settled_cross_check(sim_settings, mock)
    executed = supervisor_commands(journal)
    total = sum(executed.values())
    other = total - executed["SELECT_PROGRAM"] - executed["START"] - executed["STOP"]
    ok_starts = supervisor_commands(e for e in journal if e["result"] == "OK")["START"]
    crashes = sum(1 for r in records if r.action == "service.crash")
    print(
        f"\ncrash loop: {sum(victims_killed.values())} kills {dict(victims_killed)}, "
        f"{crashes} crashes ledgered; the mock executed {total} supervisor commands: "
        f"{executed['SELECT_PROGRAM']} selects, {executed['START']} starts "
        f"({ok_starts} OK), {executed['STOP']} stops, {other} other; "
        f"{len(problems)} disagreements with the ledger"
    )
    _assert_ledger_invariants(sim_settings, records)
    assert not problems, "the mock's journal and the ledger disagree:\n" + "\n".join(problems)


async def _past_approval(jobs: _Holder, job_id: str) -> bool:
    status = await jobs.call(lambda j: j.get(job_id))
    return status is not None and status.state not in _WAITING


async def _kill_after(launcher: Launcher, victim: str, delay_s: float) -> str:
    await asyncio.sleep(delay_s)
    await launcher.wait_up(victim, 30)
    pid = launcher.statistics()["services"][victim]["pid"]  # type: ignore[index]
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)
    await asyncio.sleep(0.05)
    await launcher.wait_up(victim, 30)
    return victim


async def _settled_cross_check(
    settings: Settings, mock: MockPlc, timeout_s: float = 5.0
) -> tuple[list[LedgerRecord], list[dict[str, object]], list[str]]:
    """The ledger, the mock's journal and what they disagree on, once the cell has settled.

    An outcome is ledgered a moment after the PLC acted, so a disagreement is read again for a
    few seconds before it counts. The ledger is read first: what it says the PLC accepted is then
    in the journal read after it.
    """
    db = ledger_paths(settings.state_dir).db
    deadline = time.monotonic() + timeout_s
    while True:
        records = search(db, limit=1_000_000)
        journal = mock.journal(since=0)
        problems = cross_check(records, journal)
        if not problems or time.monotonic() > deadline:
            return records, journal, problems
        await asyncio.sleep(0.2)


def _assert_ledger_invariants(settings: Settings, records: list[LedgerRecord]) -> None:
    paths = ledger_paths(settings.state_dir)
    report = verify(paths.db, paths.key)
    assert report.ok, report
    approved = {r.approval_id: r.seq for r in records if r.action == "approval.approve"}
    dispatched: Counter[tuple[str, str]] = Counter()
    for record in records:
        if record.source != "gateways.plc" or record.result != "dispatched":
            continue
        if record.action not in ("cell.command.select_program", "cell.command.start"):
            continue
        assert record.approval_id, f"entry {record.seq}: {record.action} without an approval"
        assert record.approval_id in approved, f"entry {record.seq}: approval never signed"
        assert approved[record.approval_id] < record.seq, (
            f"entry {record.seq}: before its signature"
        )
        dispatched[(record.approval_id, record.action)] += 1
    twice = {key: n for key, n in dispatched.items() if n > 1}
    assert not twice, f"executed more than once: {twice}"
    # And the loop did exercise execution: most rounds' approvals reached the PLC.
    started = {approval for approval, action in dispatched if action == "cell.command.start"}
    assert len(started) >= KILLS // 2, f"only {len(started)} of {KILLS} rounds started a cycle"
    crashes = [r for r in records if r.action == "service.crash"]
    assert len(crashes) >= KILLS
