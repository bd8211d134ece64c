"""Exports carry everything an auditor needs to re-verify the chain on their own."""

from __future__ import annotations

import csv
import hashlib
import hmac
import io
import json
from collections.abc import Callable, Mapping

import pytest

from cell.audit import LedgerPaths, export

COLUMNS = [
    "seq",
    "time_ns",
    "source",
    "action",
    "person",
    "parameters",
    "result",
    "cell_mode",
    "safety_revision",
    "approval_id",
    "prev_mac",
    "mac",
]
N = 10


def _auditor_mac(key: bytes, record: Mapping[str, object]) -> str:
    """The recipe from the ledger's documentation, written out independently of the library."""
    parameters = record["parameters"]
    if not isinstance(parameters, str):
        parameters = json.dumps(parameters, sort_keys=True, separators=(",", ":"))
    covered = [record[c] for c in COLUMNS[:-1]]
    covered[COLUMNS.index("parameters")] = parameters
    preimage = json.dumps(["cell.audit/1", *covered], separators=(",", ":")).encode("ascii")
    return hmac.new(key, preimage, hashlib.sha256).hexdigest()


def _auditor_check(key: bytes, records: list[dict[str, object]]) -> None:
    prev = "0" * 64
    for n, record in enumerate(records, start=1):
        assert record["seq"] == n
        assert record["prev_mac"] == prev
        assert _auditor_mac(key, record) == record["mac"]
        prev = str(record["mac"])


def test_csv_export_has_a_header_and_every_entry(filled: LedgerPaths) -> None:
    out = io.StringIO(newline="")
    report = export(filled.db, filled.key, "csv", out)
    assert (report.ok, report.entries) == (True, N)
    rows = list(csv.reader(io.StringIO(out.getvalue(), newline="")))
    assert rows[0] == COLUMNS
    assert len(rows) == N + 1
    first = dict(zip(COLUMNS, rows[1], strict=True))
    assert json.loads(first["parameters"])["program"] == "P001"
    assert len(first["mac"]) == 64


def test_csv_export_reverifies_with_only_the_key(filled: LedgerPaths) -> None:
    out = io.StringIO(newline="")
    export(filled.db, filled.key, "csv", out)
    records: list[dict[str, object]] = []
    for row in csv.DictReader(io.StringIO(out.getvalue(), newline="")):
        typed: dict[str, object] = dict(row)
        for column in ("seq", "time_ns", "safety_revision"):
            typed[column] = int(row[column])
        records.append(typed)
    _auditor_check(filled.key.read_bytes(), records)


def test_json_lines_export_reverifies_with_only_the_key(filled: LedgerPaths) -> None:
    out = io.StringIO()
    report = export(filled.db, filled.key, "json", out)
    lines = out.getvalue().splitlines()
    assert (report.ok, len(lines)) == (True, N)
    records = [json.loads(line) for line in lines]
    assert all(list(r) == COLUMNS for r in records)
    assert records[0]["parameters"] == {"comment": "ok to run", "program": "P001", "speed_pct": 51}
    _auditor_check(filled.key.read_bytes(), records)


def test_export_of_a_tampered_ledger_writes_everything_and_says_where(
    filled: LedgerPaths, tamper: Callable[..., None]
) -> None:
    tamper(filled.db, "UPDATE ledger SET person = 'nobody' WHERE seq = 4")
    out = io.StringIO()
    report = export(filled.db, filled.key, "json", out)
    assert (report.ok, report.first_bad_seq, report.reason) == (False, 4, "mac mismatch")
    lines = out.getvalue().splitlines()
    assert len(lines) == N
    assert json.loads(lines[3])["person"] == "nobody"


def test_unknown_format_is_refused(filled: LedgerPaths) -> None:
    with pytest.raises(ValueError, match="csv, json"):
        export(filled.db, filled.key, "xml", io.StringIO())  # type: ignore[arg-type]
