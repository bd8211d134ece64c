"""Typed client facade over the AuditReader capability (`audit.capnp`): frozen values only.

The server side is the ledger service itself (`cell.audit`); readers such as the console see
the value types of `cell._audittypes` and never a capnp reader.
"""

from __future__ import annotations

import json
from typing import Any

from cell._audittypes import AuditQuery, AuditRecord, AuditVerdict
from cell._errors import rpc_call

_UINT32_MAX = 0xFFFFFFFF


def _parameters(text: str) -> dict[str, object]:
    # The ledger stores a JSON object; anything else (a tampered row) is shown, never dropped.
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return {"unparsed": text}
    return value if isinstance(value, dict) else {"value": value}


def query_to_wire(query: AuditQuery, msg: Any) -> None:
    """Fill an AuditQuery struct in place."""
    msg.fromNs = max(0, query.from_ns)
    msg.toNs = max(0, query.to_ns)
    msg.person = query.person
    msg.actionPrefix = query.action_prefix
    msg.source = query.source
    msg.limit = max(0, min(query.limit, _UINT32_MAX))


def record_from_wire(msg: Any) -> AuditRecord:
    """Read an AuditRecord struct."""
    entry = msg.entry
    return AuditRecord(
        seq=int(msg.seq),
        time_ns=int(msg.timeNs),
        source=str(msg.source),
        action=str(entry.action),
        person=str(entry.person),
        parameters=_parameters(str(entry.parametersJson)),
        result=str(entry.result),
        cell_mode=str(entry.cellMode),
        safety_revision=int(entry.safetyRevision),
        approval_id=str(entry.approvalId),
    )


def verdict_from_wire(msg: Any) -> AuditVerdict:
    """Read a VerifyReport struct; its 0 for "no entry to blame" becomes None."""
    first_bad = int(msg.firstBadSeq)
    return AuditVerdict(
        ok=bool(msg.ok),
        entries=int(msg.entries),
        first_bad_seq=first_bad or None,
        reason=str(msg.reason),
    )


class AuditReaderClient:
    """Searches and verifies the audit ledger; it cannot write to it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def search(self, query: AuditQuery) -> list[AuditRecord]:
        """Stored entries matching every filter of the query, newest first."""
        call = self._cap.search_request()
        query_to_wire(query, call.query)
        response = await call.send()
        return [record_from_wire(r) for r in response.records]

    @rpc_call
    async def verify(self) -> AuditVerdict:
        """Check the whole keyed hash chain; slow on a large ledger."""
        response = await self._cap.verify()
        return verdict_from_wire(response.report)
