"""A drive action's request keeps its drive: through the approval wire and the approvals
database, and across a database written before drives were known (its migration)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from cell import ApprovalRecord, ApprovalState, schema
from cell._approvalcaps._approvalwire import record_from_wire, record_to_wire
from cell._approvaltypes import ApprovalAction
from cell.approval import ApprovalStore
from tests.cell.approval.conftest import run_request, safe_snapshot


def _record(approval_id: str, **changes: object) -> ApprovalRecord:
    return ApprovalRecord(
        approval_id=approval_id,
        request=run_request(**changes),
        state=ApprovalState.PENDING,
        requested_at_ns=1,
        expires_at_ns=2,
        safety_then=safe_snapshot(),
    )


def test_a_drive_request_keeps_its_drive_across_the_wire() -> None:
    record = _record(
        "apr-1",
        action=ApprovalAction.DRIVE_FAULT_RESET,
        program=0,
        runs=1,
        parameters={"drive": "gripper"},
    )
    msg = schema.approval.ApprovalRecord.new_message()
    record_to_wire(record, msg)
    back = record_from_wire(msg.as_reader())
    assert back == record
    assert back.request.drive == "gripper"
    assert back.request.action is ApprovalAction.DRIVE_FAULT_RESET
    plain = record_from_wire(_wired(_record("apr-2")))
    assert plain.request.parameters == {} and plain.request.drive == ""


def _wired(record: ApprovalRecord) -> object:
    msg = schema.approval.ApprovalRecord.new_message()
    record_to_wire(record, msg)
    return msg.as_reader()


def test_a_drive_request_keeps_its_drive_in_the_database(tmp_path: Path) -> None:
    path = tmp_path / "approvals.sqlite3"
    store = ApprovalStore(path)
    store.insert(
        _record("apr-1", action=ApprovalAction.DRIVE_ENABLE, parameters={"drive": "conveyor"})
    )
    store.insert(_record("apr-2"))
    store.close()
    store = ApprovalStore(path)
    try:
        drive = store.get("apr-1")
        plain = store.get("apr-2")
        assert drive is not None and plain is not None
        assert drive.request.action is ApprovalAction.DRIVE_ENABLE
        assert drive.request.parameters == {"drive": "conveyor"}
        assert plain.request.parameters == {}
    finally:
        store.close()


def test_a_database_from_before_the_drives_gains_empty_parameters(tmp_path: Path) -> None:
    path = tmp_path / "approvals.sqlite3"
    store = ApprovalStore(path)
    store.insert(_record("apr-old"))
    store.close()
    # Take the database back to schema 1, as the previous version left it.
    conn = sqlite3.connect(path)
    conn.execute("ALTER TABLE approvals DROP COLUMN parameters_json")
    conn.execute("PRAGMA user_version = 1")
    conn.commit()
    conn.close()
    store = ApprovalStore(path)
    try:
        old = store.get("apr-old")
        assert old is not None and old.request.parameters == {}
        assert int(store._conn.execute("PRAGMA user_version").fetchone()[0]) == 2
    finally:
        store.close()
