"""What tests against a running `cell run --sim` do again and again: log in, run a job behind a
second person's approval, read the ledger and the mock PLC's own command journal."""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import httpx

from cell.audit import ledger_paths, search
from tests.conftest import RunningCell, wait_for
from tests.mockplc_client import MockPlc

ROBOT_MODE = 20  # register: 2 idle, 3 running, 6 safety stop
CMD_SEQ = 103
IDLE, RUNNING = 2, 3


def mock_of(cell: RunningCell) -> MockPlc:
    """The cell's mock PLC, through its control socket and a plain Modbus client."""
    return MockPlc(cell.settings.mockplc_control, "127.0.0.1", cell.settings.plc_port)


def job_of(client: httpx.Client, job_id: str) -> dict[str, Any]:
    """GET /api/jobs/{id}."""
    response = client.get(f"/api/jobs/{job_id}")
    assert response.status_code == 200, response.text
    return dict(response.json())


def job_where(client: httpx.Client, job_id: str, state: str, substate: str | None = None) -> Any:
    """The job when it is in `state` (and `substate`), else None."""
    job = job_of(client, job_id)
    if job["state"] == state and (substate is None or job["substate"] == substate):
        return job
    return None


def pending_for(client: httpx.Client, job_id: str) -> Any:
    """The pending approval of a job, or None."""
    response = client.get("/api/approvals", params={"state": "pending"})
    assert response.status_code == 200, response.text
    mine = [a for a in response.json() if a["job_id"] == job_id]
    return mine[0] if mine else None


def ledger(cell: RunningCell) -> list[Any]:
    """Every ledger entry, newest first."""
    return search(ledger_paths(cell.settings.state_dir).db, limit=100_000)


def safe(cell: RunningCell) -> bool:
    """Whether the console reads the cell as safe."""
    safety = cell.status()["safety"]
    assert isinstance(safety, dict)
    return bool(safety["ok"])


def make_safe(cell: RunningCell) -> None:
    """Clear every fault, press the physical reset and wait for the console to read safe."""
    mock = mock_of(cell)
    mock.clear(everything=True)
    mock.request({"op": "inject", "kind": "safety-reset", "args": {}})
    wait_for(lambda: safe(cell), 15, what="the cell safe again")


@dataclass
class Operators:
    """The two operators of the four-eyes rule, logged in to the console."""

    op1: httpx.Client
    op2: httpx.Client

    @classmethod
    @contextlib.contextmanager
    def of(cls, cell: RunningCell) -> Iterator[Operators]:
        """op1 asks, op2 signs (and holds the control seat until the block ends)."""
        op1, op2 = cell.client("op1", "op1-sim"), cell.client("op2", "op2-sim")
        taken = op2.post("/api/seat/take")
        assert taken.status_code == 200, taken.text
        try:
            yield cls(op1, op2)
        finally:
            op2.post("/api/seat/release")
            for client in (op1, op2):
                client.delete("/api/session")
                client.close()

    def approve_pending(self, job_id: str) -> dict[str, Any]:
        """op2 signs the job's pending approval; returns it."""
        approval = wait_for(lambda: pending_for(self.op1, job_id), 15, what="a pending approval")
        signed = self.op2.post(
            f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"}
        )
        assert signed.status_code == 200, signed.text
        return dict(approval)

    def run_job(self, cell: RunningCell, job_id: str, program: int, runs: int) -> dict[str, Any]:
        """op1 creates and starts a job, op2 approves it; returns once the robot runs it."""
        created = self.op1.post(
            "/api/jobs",
            json={"id": job_id, "program": program, "runs_planned": runs, "start": True},
        )
        assert created.status_code == 201, created.text
        approval = self.approve_pending(job_id)
        wait_for(lambda: job_where(self.op1, job_id, "Running"), 15, what=f"{job_id} running")
        mock = mock_of(cell)
        wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == RUNNING, 10, what="robot running")
        return approval


def service_pid(cell: RunningCell, name: str) -> int:
    """The pid of one service of the cell, from the launcher's run file."""
    services = cell.run_info()["services"]
    assert isinstance(services, dict)
    return int(services[name]["pid"])


def signal_service(cell: RunningCell, name: str, signum: signal.Signals) -> None:
    """Send a signal to one service of the cell."""
    os.kill(service_pid(cell, name), signum)


def executed_since(mock: MockPlc, index: int) -> list[dict[str, Any]]:
    """The mock PLC's own journal of executed commands after entry `index`."""
    return [dict(entry) for entry in mock.journal(since=index)]


def journal_index(mock: MockPlc) -> int:
    """The index of the newest entry of the mock's journal (0 when none)."""
    answer = mock.request({"op": "journal", "since": 2**62})
    return int(answer["next"])


# -- the mock's journal against the ledger -----------------------------------------------------

# How much later than the PLC's execution a signature may be stamped and still count as before
# it. Both stamps are this host's wall clock (the ledger's when cell.audit appends an entry, the
# journal's `wall_time_ns` at the scan that acted; its `monotonic_ns` has no counterpart in the
# ledger). The signature is ledgered before the gateway's dispatch record, which is itself
# ledgered before the write, so the true margin is far larger: 2 ms only absorbs the two
# processes reading the clock at different instants.
SIGNED_BEFORE_SLACK_NS = 2_000_000
# Commands a person must have approved before the PLC may execute them.
_APPROVED_COMMANDS = frozenset({"SELECT_PROGRAM", "START"})


class LedgerEntry(Protocol):
    """What cross_check reads of a ledger entry (a LedgerRecord or an AuditRecord)."""

    @property
    def seq(self) -> int: ...
    @property
    def time_ns(self) -> int: ...
    @property
    def action(self) -> str: ...
    @property
    def result(self) -> str: ...
    @property
    def approval_id(self) -> str: ...
    @property
    def parameters(self) -> Mapping[str, object]: ...


def cross_check(
    ledger_records: Iterable[LedgerEntry],
    journal_entries: Iterable[Mapping[str, object]],
    *,
    whole_journal: bool = True,
) -> list[str]:
    """What the mock PLC's journal and the ledger disagree on, one sentence each ([] if nothing).

    Every command the mock executed from the supervisor must be in the ledger as a
    `cell.command.<kind>` entry carrying its CMD_SEQ; a select or start must carry an approval a
    person signed (`approval.approve`) before the PLC executed it; no CMD_SEQ is executed twice
    with a moving command, and no approval's select or start twice. With `whole_journal` (the
    journal from the mock's first entry on), a command the ledger says the PLC accepted must also
    be in the journal.
    """
    records = sorted(ledger_records, key=lambda r: r.seq)
    journal = list(journal_entries)
    entries = [e for e in journal if e.get("source") == "supervisor"]
    problems = _journal_gaps(journal, whole_journal)
    signed: dict[str, int] = {}
    by_cmd_seq: dict[int, list[LedgerEntry]] = {}
    for record in records:
        if record.action == "approval.approve" and record.approval_id:
            signed.setdefault(record.approval_id, record.time_ns)
        cmd_seq = record.parameters.get("cmd_seq")
        if record.action.startswith("cell.command.") and isinstance(cmd_seq, int):
            by_cmd_seq.setdefault(cmd_seq, []).append(record)
    orphans = _dispatches_without_outcome(records)
    seen_seq: dict[int, list[tuple[object, str]]] = {}
    first_by_approval: dict[tuple[str, str], str] = {}
    for entry in entries:
        seq, name = _int(entry, "seq"), entry.get("command_name")
        what = f"journal #{entry.get('index')}: {name or entry.get('command')} (CMD_SEQ {seq})"
        if name is None:
            problems.append(f"{what}: an unknown command code was executed")
        # Two stops on one number would be harmless; anything that moves, never.
        earlier = seen_seq.setdefault(seq, [])
        if earlier and (name != "STOP" or any(n != "STOP" for n, _ in earlier)):
            problems.append(f"{what}: CMD_SEQ executed twice (also {earlier[0][1]})")
        earlier.append((name, what))
        action = f"cell.command.{str(name).lower()}"
        carried = by_cmd_seq.get(seq, [])
        matched = [r for r in carried if r.action == action]
        if not matched:
            executed_ns = _int(entry, "wall_time_ns")
            if name == "STOP" and _gateway_crashed_after(records, executed_ns):
                # A stop is written before it is recorded (it never waits for the ledger);
                # a SIGKILL of the gateway in between can lose its record, and only then.
                continue
            problems.append(_unledgered(what, action, carried, orphans, executed_ns))
            continue
        if name not in _APPROVED_COMMANDS:
            continue
        approvals = sorted({r.approval_id for r in matched if r.approval_id})
        if not approvals:
            ledgered = ", ".join(f"#{r.seq}" for r in matched)
            problems.append(f"{what}: executed with no approval (ledger {ledgered})")
        for approval_id in approvals:
            key = (str(name), approval_id)
            if key in first_by_approval:
                problems.append(
                    f"{what}: {name} executed twice for approval {approval_id} "
                    f"(also {first_by_approval[key]})"
                )
            first_by_approval.setdefault(key, what)
            signed_ns = signed.get(approval_id)
            executed_ns = _int(entry, "wall_time_ns")
            if signed_ns is None:
                problems.append(f"{what}: approval {approval_id} was never signed")
            elif signed_ns > executed_ns + SIGNED_BEFORE_SLACK_NS:
                late_ms = (signed_ns - executed_ns) / 1e6
                problems.append(
                    f"{what}: approval {approval_id} was signed {late_ms:.1f} ms after "
                    "the PLC executed it"
                )
    if whole_journal:
        problems += _accepted_but_not_executed(records, entries)
    return problems


# How soon after a stop a gateway crash must be recorded to explain the stop's missing record.
STOP_RECORD_CRASH_WINDOW_NS = 2_000_000_000


def _gateway_crashed_after(records: list[LedgerEntry], executed_ns: int) -> bool:
    return any(
        r.action == "service.crash"
        and r.parameters.get("service") == "gateways.plc"
        and executed_ns <= r.time_ns <= executed_ns + STOP_RECORD_CRASH_WINDOW_NS
        for r in records
    )


def settled_cross_check(
    cell: RunningCell, timeout_s: float = 5.0
) -> tuple[list[str], list[dict[str, Any]]]:
    """cross_check of the cell's whole ledger and journal, and the journal it read.

    Read again while it finds something, until `timeout_s`: the outcome of a command is ledgered
    a moment after the PLC acted on it, so a cell still busy may be caught in between.
    """
    mock = mock_of(cell)
    deadline = time.monotonic() + timeout_s
    while True:
        # The ledger first: what it says the PLC accepted is then in the journal read after.
        records = ledger(cell)
        journal = executed_since(mock, 0)
        problems = cross_check(records, journal)
        if not problems or time.monotonic() > deadline:
            return problems, journal
        time.sleep(0.1)


def supervisor_commands(journal_entries: Iterable[Mapping[str, object]]) -> Counter[str]:
    """How many commands of each name the mock executed from the supervisor, for reports."""
    return Counter(
        str(e.get("command_name")) for e in journal_entries if e.get("source") == "supervisor"
    )


def _int(entry: Mapping[str, object], key: str) -> int:
    value = entry.get(key)
    assert isinstance(value, int), f"journal entry {entry.get('index')}: {key} is {value!r}"
    return value


def _journal_gaps(entries: list[Mapping[str, object]], whole_journal: bool) -> list[str]:
    # The index runs on without gaps: a jump means entries were dropped or not read.
    indexes = [_int(e, "index") for e in entries]
    problems = []
    if whole_journal and indexes and indexes[0] != 1:
        problems.append(f"journal: starts at entry {indexes[0]}, not 1 (older ones dropped)")
    for before, after in itertools.pairwise(indexes):
        if after == before + 2:
            problems.append(f"journal: entry {before + 1} missing")
        elif after != before + 1:
            problems.append(f"journal: entries {before + 1}..{after - 1} missing")
    return problems


def _dispatches_without_outcome(records: list[LedgerEntry]) -> list[LedgerEntry]:
    # A dispatch record is written before the write, its outcome (with the CMD_SEQ) after.
    answered = {r.parameters.get("dispatch_ledger_seq") for r in records}
    return [r for r in records if r.result == "dispatched" and r.seq not in answered]


def _unledgered(
    what: str,
    action: str,
    carried: list[LedgerEntry],
    orphans: list[LedgerEntry],
    executed_ns: int,
) -> str:
    if carried:
        others = ", ".join(f"#{r.seq} {r.action}" for r in carried)
        return f"{what}: not in the ledger as {action}; that CMD_SEQ is ledgered as {others}"
    text = f"{what}: not in the ledger (no {action} entry carries this CMD_SEQ)"
    # Name the likeliest record of it: the newest dispatch of that kind left without an outcome.
    earlier = [r for r in orphans if r.action == action and r.time_ns <= executed_ns]
    if earlier:
        orphan = earlier[-1]
        before_ms = (executed_ns - orphan.time_ns) / 1e6
        text += (
            f"; ledger #{orphan.seq} dispatched {action} (approval {orphan.approval_id or '-'}) "
            f"{before_ms:.0f} ms before it and has no outcome"
        )
    return text


def _accepted_but_not_executed(
    records: list[LedgerEntry], entries: list[Mapping[str, object]]
) -> list[str]:
    executed = {
        (_int(e, "seq"), f"cell.command.{str(e.get('command_name')).lower()}") for e in entries
    }
    problems = []
    for record in records:
        cmd_seq = record.parameters.get("cmd_seq")
        if record.result != "accepted" or not isinstance(cmd_seq, int):
            continue
        if record.action.startswith("cell.command.") and (cmd_seq, record.action) not in executed:
            problems.append(
                f"ledger #{record.seq}: {record.action} accepted as CMD_SEQ {cmd_seq}, "
                "which the mock's journal does not have"
            )
    return problems
