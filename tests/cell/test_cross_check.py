"""cross_check, the mock PLC's journal against the ledger, on made-up evidence.

The journal and ledger here are written by hand, so that each way the two can disagree is seen
named: a command the ledger does not carry, a start executed twice for one approval, a start
nobody signed, a signature stamped after the PLC acted.
"""

from __future__ import annotations

from collections.abc import Iterator

from cell import AuditRecord
from tests.cell_flow import SIGNED_BEFORE_SLACK_NS, cross_check

T0 = 1_767_000_000_000_000_000  # wall clock, ns
MS = 1_000_000


class _Evidence:
    """A ledger and a journal, built step by step the way a cell writes them."""

    def __init__(self) -> None:
        self.ledger: list[AuditRecord] = []
        self.journal: list[dict[str, object]] = []
        self._cmd_seq = 0
        self._seqs: Iterator[int] = iter(range(1, 1_000))

    def _ledger(self, at_ms: float, action: str, result: str, **fields: object) -> AuditRecord:
        approval_id = str(fields.pop("approval_id", ""))
        record = AuditRecord(
            seq=next(self._seqs),
            time_ns=T0 + int(at_ms * MS),
            source="gateways.plc" if action.startswith("cell.command.") else "cell.approval",
            action=action,
            person="op2",
            parameters=dict(fields),
            result=result,
            approval_id=approval_id,
        )
        self.ledger.append(record)
        return record

    def sign(self, at_ms: float, approval_id: str) -> None:
        """op2 signs an approval."""
        self._ledger(at_ms, "approval.approve", "approved", approval_id=approval_id)

    def execute(
        self,
        at_ms: float,
        name: str,
        approval_id: str = "",
        *,
        ledgered: bool = True,
        outcome: str = "accepted",
        dispatch_names_seq: bool = True,
    ) -> int:
        """The gateway dispatches (the record names the CMD_SEQ it will write, as the gateway
        does), the PLC executes 5 ms later, the outcome is ledgered after."""
        self._cmd_seq += 1
        kind = f"cell.command.{name.lower()}"
        dispatch = None
        if name != "STOP":  # a stop is recorded only after its write
            seq_field = {"cmd_seq": self._cmd_seq} if dispatch_names_seq else {}
            dispatch = self._ledger(at_ms, kind, "dispatched", approval_id=approval_id, **seq_field)
        self.journal.append(
            {
                "index": len(self.journal) + 1,
                "source": "supervisor",
                "seq": self._cmd_seq,
                "command": {"START": 1, "STOP": 2, "SELECT_PROGRAM": 7}[name],
                "command_name": name,
                "program": 2 if name != "STOP" else None,
                "result": "OK",
                "wall_time_ns": T0 + int((at_ms + 5) * MS),
                "monotonic_ns": 1_000 + int((at_ms + 5) * MS),
            }
        )
        if ledgered:
            extra: dict[str, object] = {"cmd_seq": self._cmd_seq}
            if dispatch is not None:
                extra["dispatch_ledger_seq"] = dispatch.seq
            self._ledger(at_ms + 8, kind, outcome, approval_id=approval_id, **extra)
        return self._cmd_seq

    def run_job(self, at_ms: float, approval_id: str) -> None:
        """One job's way: signed, selected, started."""
        self.sign(at_ms, approval_id)
        self.execute(at_ms + 10, "SELECT_PROGRAM", approval_id)
        self.execute(at_ms + 30, "START", approval_id)


def test_a_clean_run_has_nothing_to_report() -> None:
    evidence = _Evidence()
    evidence.run_job(0, "A-1")
    evidence.execute(500, "STOP")
    evidence.execute(510, "STOP")  # stops need no approval and may come in numbers
    evidence.run_job(1_000, "A-2")
    assert cross_check(evidence.ledger, evidence.journal) == []


def test_a_missing_entry_a_double_start_and_an_unsigned_start_are_each_named() -> None:
    evidence = _Evidence()
    evidence.run_job(0, "A-1")
    missing = evidence.execute(100, "STOP", ledgered=False)
    again = evidence.execute(200, "START", "A-1")  # the same approval's start, once more
    unsigned = evidence.execute(300, "START", "A-9")  # nobody signed A-9

    problems = cross_check(evidence.ledger, evidence.journal)

    assert len(problems) == 3, problems
    assert f"journal #3: STOP (CMD_SEQ {missing}): not in the ledger" in problems[0]
    assert problems[1] == (
        f"journal #4: START (CMD_SEQ {again}): START executed twice for approval A-1 "
        "(also journal #2: START (CMD_SEQ 2))"
    )
    assert problems[2] == f"journal #5: START (CMD_SEQ {unsigned}): approval A-9 was never signed"


def test_a_start_whose_dispatch_names_its_seq_is_ledgered_even_without_an_outcome() -> None:
    evidence = _Evidence()
    evidence.sign(0, "A-1")
    evidence.execute(10, "SELECT_PROGRAM", "A-1")
    evidence.execute(30, "START", "A-1", ledgered=False)  # the gateway died after the write
    assert cross_check(evidence.ledger, evidence.journal) == []


def test_a_dispatch_without_its_seq_and_no_outcome_is_named_pointing_at_the_dispatch() -> None:
    evidence = _Evidence()
    evidence.sign(0, "A-1")
    evidence.execute(10, "SELECT_PROGRAM", "A-1")
    # As gateways before the fix recorded it: the dispatch carried no CMD_SEQ.
    evidence.execute(30, "START", "A-1", ledgered=False, dispatch_names_seq=False)

    [problem] = cross_check(evidence.ledger, evidence.journal)

    assert "journal #2: START (CMD_SEQ 2): not in the ledger" in problem
    assert "ledger #4 dispatched cell.command.start (approval A-1) 5 ms before it" in problem


def test_a_signature_stamped_after_the_plc_acted_is_named_beyond_the_slack() -> None:
    # The start executes at 35 ms (see _Evidence.execute).
    within = _Evidence()
    within.sign(35 + SIGNED_BEFORE_SLACK_NS / MS, "A-1")
    within.execute(30, "START", "A-1")
    assert cross_check(within.ledger, within.journal) == []

    late = _Evidence()
    late.sign(45, "A-1")
    late.execute(30, "START", "A-1")
    assert cross_check(late.ledger, late.journal) == [
        "journal #1: START (CMD_SEQ 1): approval A-1 was signed 10.0 ms after the PLC executed it"
    ]


def test_a_start_without_approval_and_a_cmd_seq_executed_twice_are_named() -> None:
    evidence = _Evidence()
    evidence.execute(0, "START", dispatch_names_seq=False)  # no approval id in the ledger
    evidence.journal.append(dict(evidence.journal[0], index=2))  # the PLC ran CMD_SEQ 1 again

    problems = cross_check(evidence.ledger, evidence.journal)

    assert problems == [
        "journal #1: START (CMD_SEQ 1): executed with no approval (ledger #2)",
        "journal #2: START (CMD_SEQ 1): CMD_SEQ executed twice (also journal #1: START "
        "(CMD_SEQ 1))",
        "journal #2: START (CMD_SEQ 1): executed with no approval (ledger #2)",
    ]


def test_the_journal_and_ledger_are_read_as_wholes() -> None:
    evidence = _Evidence()
    evidence.run_job(0, "A-1")
    evidence.execute(100, "STOP")
    del evidence.journal[1]  # the start's entry: as if the mock had dropped it

    problems = cross_check(evidence.ledger, evidence.journal)

    assert problems == [
        "journal: entry 2 missing",
        "ledger #5: cell.command.start accepted as CMD_SEQ 2, which the mock's journal does not "
        "have",
    ]
    # A slice of the journal from a later index is judged only on what it holds.
    assert cross_check(evidence.ledger, evidence.journal[1:], whole_journal=False) == []


def test_a_stop_whose_record_a_gateway_crash_took_is_not_a_disagreement() -> None:
    evidence = _Evidence()
    evidence.execute(0, "STOP", ledgered=False)
    assert len(cross_check(evidence.ledger, evidence.journal)) == 1, "unexplained: named"
    # The gateway was SIGKILLed right after the write, before the stop's record went out.
    evidence._ledger(40, "service.crash", "crashed", service="gateways.plc", exit_code=-9)
    assert cross_check(evidence.ledger, evidence.journal) == []
    # A crash of any other service explains nothing.
    other = _Evidence()
    other.execute(0, "STOP", ledgered=False)
    other._ledger(40, "service.crash", "crashed", service="jobs", exit_code=-9)
    assert len(cross_check(other.ledger, other.journal)) == 1
