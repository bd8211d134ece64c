"""`/api/audit`: who did what, when: ledger search, verification and export (CSV and JSON).

The console holds only the ledger's reader: it can search and verify, never write, edit or
delete. A verification reads the whole chain, so one runs at a time per console, and each is
itself recorded in the ledger with the person who asked for it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Depends, Query
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from cell._audittypes import AUDIT_SEARCH_MAX, AuditQuery, AuditRecord, AuditVerdict
from cell._errors import CapabilityError, ServiceUnavailable
from cell._types import AuditEntryDraft
from web._auth import Caller, CallerDep
from web._console import Console, ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError, answer, checked_ns
from web._ports import AuditPort

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/audit", tags=["audit"], responses=COMMON_RESPONSES)

SEARCH_LIMIT_MAX = 1000
SEARCH_LIMIT_DEFAULT = 200
# An export may ask for as many entries as the ledger service answers to one search.
EXPORT_LIMIT_MAX = AUDIT_SEARCH_MAX
VERIFY_ACTION = "ledger.verify"

_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_MICROSECOND = timedelta(microseconds=1)


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class AuditRecordOut(_Response):
    """One ledger entry: who did what, when, through which service, and what came of it."""

    seq: int = Field(description="The entry's place in the hash chain; +1 per entry.")
    time: datetime | None = Field(description="When the ledger stored it (UTC).")
    source: str = Field(description="The service that wrote it (baked into its writer).")
    person: str = Field(description="The person it was done for; empty for a service's own.")
    action: str = Field(description="What was done: `job.store`, `identity.login`, ...")
    parameters: dict[str, object] = Field(description="The action's details, as stored.")
    result: str
    cell_mode: str = Field(description="The cell mode when it was done.")
    safety_revision: int = Field(description="The safety snapshot revision it was decided on.")
    approval_id: str | None = Field(description="The approval it was done under, if any.")


class VerifyOut(_Response):
    """The verdict on the whole ledger: intact, or the first entry that fails and why."""

    ok: bool
    entries: int = Field(description="Entries in the ledger when it was checked.")
    first_bad_seq: int | None = Field(description="The first wrong or missing entry, if one is.")
    reason: str = Field(description='"ok", or what is wrong: "mac mismatch", "sequence gap", ...')


@dataclass(frozen=True, slots=True)
class AuditFilters:
    """The filters every search and export takes; empty strings and zeros mean "any"."""

    from_ns: int
    to_ns: int
    person: str
    action_prefix: str
    source: str

    def query(self, limit: int) -> AuditQuery:
        """The ledger query for these filters."""
        return AuditQuery(
            from_ns=self.from_ns,
            to_ns=self.to_ns,
            person=self.person,
            action_prefix=self.action_prefix,
            source=self.source,
            limit=limit,
        )


def time_of(wall_ns: int) -> datetime | None:
    """Wall-clock ns as UTC, rounded down to the microsecond (so `to` pages without repeats)."""
    if wall_ns <= 0:
        return None
    return _EPOCH + timedelta(microseconds=wall_ns // 1000)


def _ns(field: str, at: datetime | None) -> int:
    if at is None:
        return 0
    if at.tzinfo is None or at.utcoffset() is None:
        raise ApiError(
            422,
            f"{field}: give the time with its UTC offset (e.g. 2026-01-31T14:00:00+01:00 or ...Z)",
            extra={"field": field},
        )
    # Exact integer arithmetic: a float timestamp would move the bound by a few hundred ns.
    return checked_ns(field, (at - _EPOCH) // _MICROSECOND * 1000)


FromQ = Annotated[
    datetime | None, Query(alias="from", description="ISO 8601 with offset; entries at or after.")
]
ToQ = Annotated[
    datetime | None, Query(description="ISO 8601 with offset; entries before (not at) it.")
]
PersonQ = Annotated[str, Query(max_length=200, description="Exact user name; default: anyone.")]
ActionQ = Annotated[
    str, Query(max_length=200, description="Start of the action name, e.g. `job.` or `identity`.")
]
SourceQ = Annotated[str, Query(max_length=100, description="Writing service, e.g. `web`, `jobs`.")]


def _filters(
    from_: FromQ = None,
    to: ToQ = None,
    person: PersonQ = "",
    action: ActionQ = "",
    source: SourceQ = "",
) -> AuditFilters:
    from_ns, to_ns = _ns("from", from_), _ns("to", to)
    if from_ns and to_ns and to_ns <= from_ns:
        raise ApiError(422, "to: must be later than from", extra={"field": "to"})
    return AuditFilters(
        from_ns=from_ns, to_ns=to_ns, person=person, action_prefix=action, source=source
    )


FiltersDep = Annotated[AuditFilters, Depends(_filters)]


def _audit(console: Console) -> AuditPort:
    if console.audit is None:
        raise ServiceUnavailable("this console was started without the audit ledger's reader")
    return console.audit


def record_out(record: AuditRecord) -> AuditRecordOut:
    """The API view of a ledger entry."""
    return AuditRecordOut(
        seq=record.seq,
        time=time_of(record.time_ns),
        source=record.source,
        person=record.person,
        action=record.action,
        parameters=dict(record.parameters),
        result=record.result,
        cell_mode=record.cell_mode,
        safety_revision=record.safety_revision,
        approval_id=record.approval_id or None,
    )


AUDIT_CSV_COLUMNS = (
    "seq",
    "time",
    "source",
    "person",
    "action",
    "parameters",
    "result",
    "cell_mode",
    "safety_revision",
    "approval_id",
)


def _inert(text: str) -> str:
    # People type user names, comments and job ids; a spreadsheet runs "=..." as a formula.
    return "'" + text if text[:1] in ("=", "+", "-", "@", "\t", "\r") else text


def audit_csv(records: Iterable[AuditRecordOut]) -> str:
    """The entries as CSV with a header row, every text cell safe to open in a spreadsheet."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(AUDIT_CSV_COLUMNS)
    for r in records:
        texts = (
            r.time.isoformat().replace("+00:00", "Z") if r.time is not None else "",
            r.source,
            r.person,
            r.action,
            json.dumps(r.parameters, sort_keys=True, ensure_ascii=False),
            r.result,
            r.cell_mode,
        )
        writer.writerow(
            [r.seq, *(_inert(t) for t in texts), r.safety_revision, _inert(r.approval_id or "")]
        )
    return out.getvalue()


_RECORDS_JSON = TypeAdapter(list[AuditRecordOut])


def _attachment(
    console: Console, export: _Export, body: str | bytes, suffix: str, media_type: str
) -> Response:
    stamp = datetime.fromtimestamp(console.clock.wall_ns() // 1_000_000_000, tz=UTC)
    name = f"audit-ledger-{stamp:%Y%m%dT%H%M%SZ}.{suffix}"
    return Response(
        body,
        media_type=media_type,
        headers={
            "Content-Disposition": f'attachment; filename="{name}"',
            "X-Audit-Entries": str(len(export.records)),
            "X-Audit-Complete": "false" if export.older_left_out else "true",
        },
    )


@dataclass(frozen=True, slots=True)
class _Export:
    """The entries of an export, and whether older matching entries were left out by its limit."""

    records: list[AuditRecordOut]
    older_left_out: bool


async def _export(console: Console, filters: AuditFilters, limit: int) -> _Export:
    records = await _audit(console).search(filters.query(limit))
    older = False
    if records and len(records) >= limit:
        # Full: does anything else match at or before the oldest entry's time? Entries can share
        # a time, so ask for one more than the export holds at that time.
        oldest_ns = min(record.time_ns for record in records)
        at_oldest = sum(1 for record in records if record.time_ns == oldest_ns)
        up_to_oldest = dataclasses.replace(filters, to_ns=oldest_ns + 1)
        found = await _audit(console).search(up_to_oldest.query(at_oldest + 1))
        older = len(found) > at_oldest
    return _Export([record_out(record) for record in records], older)


async def _search(console: Console, filters: AuditFilters, limit: int) -> list[AuditRecordOut]:
    records = await _audit(console).search(filters.query(limit))
    return [record_out(record) for record in records]


@router.get("", response_model=list[AuditRecordOut])
async def search_ledger(
    console: ConsoleDep,
    filters: FiltersDep,
    limit: Annotated[int, Query(ge=1, le=SEARCH_LIMIT_MAX)] = SEARCH_LIMIT_DEFAULT,
) -> list[AuditRecordOut]:
    """Ledger search: the newest `limit` entries matching every filter, newest first.

    For the next page, ask again with `to` set to the `time` of the oldest entry you have.
    """
    return await _search(console, filters, limit)


ExportLimitQ = Annotated[int, Query(ge=1, le=EXPORT_LIMIT_MAX)]


@router.get(
    "/export.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}, "description": "The entries as CSV."}},
)
async def export_csv(
    console: ConsoleDep, filters: FiltersDep, limit: ExportLimitQ = EXPORT_LIMIT_MAX
) -> Response:
    """The same search as a CSV file, newest first; parameters as JSON text in one column.

    At most `limit` entries, the newest; the `X-Audit-Complete` header says `false` when older
    matching entries were left out (narrow the time range, or export again with `to` set to
    the oldest entry's time).
    """
    export = await _export(console, filters, limit)
    return _attachment(console, export, audit_csv(export.records), "csv", "text/csv; charset=utf-8")


@router.get(
    "/export.json",
    response_class=Response,
    responses={200: {"model": list[AuditRecordOut], "description": "The entries as a file."}},
)
async def export_json(
    console: ConsoleDep, filters: FiltersDep, limit: ExportLimitQ = EXPORT_LIMIT_MAX
) -> Response:
    """The same search as a JSON file: an array of entries as `GET /api/audit` gives them.

    At most `limit` entries, the newest; `X-Audit-Complete` as for the CSV export.
    """
    export = await _export(console, filters, limit)
    body = _RECORDS_JSON.dump_json(export.records)
    return _attachment(console, export, body, "json", "application/json")


@router.post(
    "/verify",
    response_model=VerifyOut,
    responses={409: answer("A verification is already running on this console; try later.")},
)
async def verify_ledger(caller: CallerDep, console: ConsoleDep) -> VerifyOut:
    """Check the whole keyed hash chain (it changes nothing; it is a POST because it is slow).

    The verification is recorded in the ledger as `ledger.verify`, with who asked for it.
    """
    port = _audit(console)
    gate = console.audit_verifying
    if gate.locked():
        raise ApiError(
            409, "a verification of the ledger is already running; try again when it has ended"
        )
    async with gate:
        verdict = await port.verify()
    await _record_verification(console, caller, verdict)
    return VerifyOut(
        ok=verdict.ok,
        entries=verdict.entries,
        first_bad_seq=verdict.first_bad_seq,
        reason=verdict.reason,
    )


async def _record_verification(console: Console, caller: Caller, verdict: AuditVerdict) -> None:
    if console.record is None:
        return
    parameters: dict[str, object] = {
        "entries": verdict.entries,
        "reason": verdict.reason,
        "terminal": caller.terminal,
    }
    if verdict.first_bad_seq is not None:
        parameters["first_bad_seq"] = verdict.first_bad_seq
    draft = AuditEntryDraft(
        action=VERIFY_ACTION,
        result="ok" if verdict.ok else "failed",
        person=caller.session.username,
        parameters=parameters,
    )
    try:
        await console.record(draft)
    except CapabilityError as err:
        # The verdict stands and is shown; the missing entry is in the log for the owner.
        log.warning("could not record a ledger verification in the ledger: %s", err)
