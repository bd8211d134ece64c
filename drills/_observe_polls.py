"""What the event stream does not carry, read over HTTP only while a drill's expectations need
it: the ledger entries written since the drill began, and approvals after they left the
pending list. Polled no faster than every 0.1 s (two cores are shared with the cell)."""

from __future__ import annotations

import asyncio
import logging
from datetime import UTC, datetime
from typing import Any
from urllib.parse import quote

from drills._observe import Recorder
from drills._observe_console import ConsoleError, ConsoleObserver, Sessions
from drills._results import Lane, LedgerRange

log = logging.getLogger(__name__)

LEDGER_POLL_S = 0.2
APPROVAL_POLL_S = 0.1
LEDGER_PAGE = 1000
# Approval states after which nothing changes any more.
FINAL_APPROVAL_STATES = ("rejected", "expired", "cancelled", "executed", "failed")


def _iso(wall_ns: int) -> str:
    return datetime.fromtimestamp(wall_ns / 1e9, UTC).isoformat()


def _wall_ns(text: str | None) -> int | None:
    if not text:
        return None
    try:
        return int(datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp() * 1e9)
    except ValueError:
        return None


async def ledger_newest_seq(sessions: Sessions) -> int:
    """The newest ledger entry's seq now (0 for an empty ledger)."""
    newest = await sessions.get_json("/api/audit", params={"limit": 1})
    return int(newest[0]["seq"]) if newest else 0


async def ledger_since(sessions: Sessions, after_seq: int, from_wall_ns: int) -> list[Any]:
    """Ledger entries with a seq above `after_seq`, oldest first (searched from a second
    before the drill began, as the ledger's clock and ours are read a moment apart)."""
    entries = await sessions.get_json(
        "/api/audit", params={"from": _iso(from_wall_ns - 1_000_000_000), "limit": LEDGER_PAGE}
    )
    return sorted((e for e in entries if int(e["seq"]) > after_seq), key=lambda e: e["seq"])


async def ledger_poller(sessions: Sessions, recorder: Recorder, after_seq: int) -> None:
    """Until cancelled: each new ledger entry as a `ledger` sample, stamped when it was stored."""
    record = recorder.record
    seen = after_seq
    while True:
        try:
            for entry in await ledger_since(sessions, seen, record.wall0_ns):
                seen = max(seen, int(entry["seq"]))
                wall = _wall_ns(entry.get("time"))
                at_ns = None if wall is None else record.t0_ns + (wall - record.wall0_ns)
                if at_ns is not None:
                    at_ns = min(at_ns, recorder.clock.monotonic_ns())
                recorder.entry("ledger", entry, at_ns)
        except ConsoleError as err:
            log.debug("ledger poll: %s", err)
        await asyncio.sleep(LEDGER_POLL_S)


async def approval_poller(console: ConsoleObserver, recorder: Recorder) -> None:
    """Until cancelled: the drill's approvals that left the pending list, read by id until they
    reach a final state; and those the jobs name that the list never showed."""
    while True:
        approvals: dict[str, Any] = dict(recorder.last("approvals") or {})
        jobs: dict[str, Any] = dict(recorder.last("jobs") or {})
        ids = {a_id for a_id, a in approvals.items() if a.get("state") != "pending"}
        ids -= {a_id for a_id, a in approvals.items() if a.get("state") in FINAL_APPROVAL_STATES}
        ids |= {str(j["approval_id"]) for j in jobs.values() if j.get("approval_id")} - set(
            approvals
        )
        for a_id in sorted(ids):
            try:
                await console.approval_refresh(a_id)
            except ConsoleError as err:
                log.debug("approval %s: %s", a_id, err)
        await asyncio.sleep(APPROVAL_POLL_S)


async def ledger_range(sessions: Sessions, after_seq: int, from_wall_ns: int) -> LedgerRange:
    """The entries written since `after_seq`, and the whole chain verified."""
    entries = await ledger_since(sessions, after_seq, from_wall_ns)
    response = await sessions.call("viewer", "POST", "/api/audit/verify")
    if response.status_code != 200:
        verified, reason = False, f"verify: HTTP {response.status_code}"
    else:
        verdict = response.json()
        verified, reason = bool(verdict.get("ok")), str(verdict.get("reason"))
    seqs = [int(e["seq"]) for e in entries]
    return LedgerRange(
        first_seq=min(seqs) if seqs else None,
        last_seq=max(seqs) if seqs else None,
        entries=len(seqs),
        verified=verified,
        verify_reason=reason,
    )


JOB_POLL_S = 0.1


def _at_ns(recorder: Recorder, wall_text: str | None) -> int | None:
    """A wall-clock stamp of the cell's as this drill's monotonic clock (never in the future)."""
    wall = _wall_ns(wall_text)
    if wall is None:
        return None
    record = recorder.record
    return min(record.t0_ns + (wall - record.wall0_ns), recorder.clock.monotonic_ns())


async def job_poller(sessions: Sessions, recorder: Recorder, jobs: dict[str, str]) -> None:
    """Until cancelled: the drill's jobs read by id, each state change stamped with the time
    the job's own history gives it (the event stream carries jobs up to a second late)."""
    seen: dict[str, int] = {}  # cell job id -> history entries already on the timeline
    last_state: dict[str, str] = {}
    while True:
        for local, cell_id in list(jobs.items()):
            response = await _get_job(sessions, cell_id)
            if response is None:
                continue
            history = list(response.get("history") or [])
            for entry in history[seen.get(cell_id, 0) :]:
                state = str(entry.get("state"))
                if entry.get("substate"):
                    state += f"/{entry['substate']}"
                if last_state.get(cell_id) == state:
                    continue  # a history entry that only gives a reason (approval asked)
                last_state[cell_id] = state
                recorder.note(
                    Lane.JOB,
                    f"{local} {state}",
                    {"id": cell_id, "reason": entry.get("reason"), "by": entry.get("by")},
                    _at_ns(recorder, entry.get("at")),
                )
            seen[cell_id] = len(history)
            current = dict(recorder.last("jobs") or {})
            summary = {k: v for k, v in response.items() if k not in ("history", "parameters")}
            if current.get(cell_id) != summary:
                current[cell_id] = summary
                stamp = _at_ns(recorder, history[-1].get("at")) if history else None
                recorder.set("jobs", current, stamp)
        await asyncio.sleep(JOB_POLL_S)


async def _get_job(sessions: Sessions, cell_id: str) -> dict[str, Any] | None:
    try:
        response = await sessions.call("viewer", "GET", f"/api/jobs/{quote(cell_id, safe='')}")
    except ConsoleError as err:
        log.debug("job %s: %s", cell_id, err)
        return None
    if response.status_code != 200:
        return None
    body: dict[str, Any] = response.json()
    return body
