"""The job book's ledger entries, sent to the ledger in order; a failing ledger is retried, never
skipped, and logged once when it starts failing and once when it takes entries again."""

from __future__ import annotations

import asyncio
import logging

from cell import Clock
from jobs._book import JobBook
from jobs._ports import AuditRecorder

log = logging.getLogger(__name__)

RETRY_FIRST_S = 1.0
RETRY_MAX_S = 30.0


async def pump_audit(
    book: JobBook, audit: AuditRecorder, clock: Clock, idle: asyncio.Event
) -> None:
    """Send the book's ledger entries for ever; `idle` is set while nothing waits to be sent."""
    failing = False
    async for draft in book.audit_drafts():
        idle.clear()
        delay_s = RETRY_FIRST_S
        while True:
            try:
                await audit(draft)
            except asyncio.CancelledError:
                book.requeue_audit(draft)
                raise
            except Exception as err:
                if not failing:
                    log.warning("the ledger does not take job entries (%s); retrying", err)
                    failing = True
                await clock.sleep(delay_s)
                delay_s = min(delay_s * 2, RETRY_MAX_S)
                continue
            if failing:
                log.info("the ledger takes job entries again")
                failing = False
            break
        if not book.audit_backlog:
            idle.set()
