"""The `cell.audit` service: the ledger's one writer, behind per-service writer capabilities."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator
from typing import Any

from cell import _schema as schema
from cell._runtime import Exports, ServiceContext
from cell.audit._ledger import AuditEntry, Ledger, ledger_paths, search, verify

log = logging.getLogger(__name__)


def _parameters(text: str) -> dict[str, object]:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return {"unparsed": text}
    return value if isinstance(value, dict) else {"value": value}


class _Writer(schema.audit.AuditWriter.Server):  # type: ignore[misc]
    """Appends under one service's name; the caller cannot choose another."""

    def __init__(self, ledger: Ledger, source: str) -> None:
        self._writer = ledger.writer_for(source)

    async def append(self, entry: Any, _context: Any, **_: Any) -> None:
        record = AuditEntry(
            action=str(entry.action),
            person=str(entry.person),
            parameters=_parameters(str(entry.parametersJson)),
            result=str(entry.result),
            cell_mode=str(entry.cellMode),
            safety_revision=int(entry.safetyRevision),
            approval_id=str(entry.approvalId),
        )
        # fsync happens here; a thread keeps the event loop answering other calls meanwhile.
        stored = await asyncio.to_thread(self._writer.append, record)
        _context.results.seq = stored.seq


class _Minter(schema.audit.AuditMinter.Server):  # type: ignore[misc]
    def __init__(self, ledger: Ledger) -> None:
        self._ledger = ledger

    async def writerFor(self, service: str, _context: Any, **_: Any) -> None:
        _context.results.writer = _Writer(self._ledger, str(service))


class _Reader(schema.audit.AuditReader.Server):  # type: ignore[misc]
    def __init__(self, context: ServiceContext) -> None:
        self._paths = ledger_paths(context.settings.state_path)

    async def search(self, query: Any, _context: Any, **_: Any) -> None:
        records = await asyncio.to_thread(
            search,
            self._paths.db,
            start_ns=int(query.fromNs) or None,
            end_ns=int(query.toNs) or None,
            person=str(query.person) or None,
            action_prefix=str(query.actionPrefix) or None,
            source=str(query.source) or None,
            limit=min(int(query.limit), 5000),
            newest_first=True,
        )
        out = _context.results.init("records", len(records))
        for slot, record in zip(out, records, strict=True):
            slot.seq = record.seq
            slot.timeNs = record.time_ns
            slot.source = record.source
            slot.mac = record.mac
            slot.entry.action = record.action
            slot.entry.person = record.person
            slot.entry.parametersJson = json.dumps(dict(record.parameters), sort_keys=True)
            slot.entry.result = record.result
            slot.entry.cellMode = record.cell_mode
            slot.entry.safetyRevision = max(0, record.safety_revision)
            slot.entry.approvalId = record.approval_id

    async def verify(self, _context: Any, **_: Any) -> None:
        report = await asyncio.to_thread(verify, self._paths.db, self._paths.key)
        out = _context.results.init("report")
        out.ok = report.ok
        out.entries = report.entries
        out.firstBadSeq = report.first_bad_seq or 0
        out.reason = report.reason


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Open the ledger (refusing a tampered or mis-keyed one) and serve it."""
    paths = ledger_paths(context.settings.state_path)
    with Ledger(paths.db, paths.key, context.clock.wall_ns, head_path=paths.head) as ledger:
        log.info("ledger open", extra={"entries": ledger.statistics().entries, "db": str(paths.db)})
        yield Exports(servers={"auditMinter": _Minter(ledger), "auditReader": _Reader(context)})
