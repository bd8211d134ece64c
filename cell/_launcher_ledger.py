"""The launcher's own ledger entries, queued while the ledger service is not there to take them.

The launcher records what it does (services started, crashed, restarted, stopped; the ledger
verified) in the same ledger as every service. Entries made before the ledger is up, or while it
is down, wait here in order and go in once it is back. A run file left behind by a launcher that
never stopped cleanly is recorded too, at the next start.
"""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

from cell._authority import AUDIT
from cell._caps import AuditWriterClient
from cell._types import AuditEntryDraft

log = logging.getLogger("cell.launcher")


class LedgerQueue:
    """The launcher's ledger entries not yet in the ledger."""

    def __init__(self, up: dict[str, asyncio.Event]) -> None:
        self._up = up
        self._launcher_audit: AuditWriterClient | None = None
        self._pending_audit: list[AuditEntryDraft] = []
        self._audit_lock = asyncio.Lock()

    async def connect(self, writer: AuditWriterClient) -> None:
        """Write through `writer` from now on (the ledger is up), starting with what waits."""
        self._launcher_audit = writer
        await self.flush()

    async def record(self, action: str, result: str, parameters: dict[str, object]) -> None:
        """Queue an entry and send what waits, if the ledger is up."""
        draft = AuditEntryDraft(action=action, result=result, parameters=parameters)
        self._pending_audit.append(draft)
        await self.flush()

    async def flush(self) -> None:
        """Send what waits, in order, as far as the ledger takes it."""
        # Entries made while the ledger service is down wait here and go in once it is back.
        # One flush at a time, so two callers never append (or drop) the same entry.
        async with self._audit_lock:
            while self._pending_audit:
                if self._launcher_audit is None or not self._up[AUDIT].is_set():
                    return
                try:
                    await self._launcher_audit.append(self._pending_audit[0])
                except Exception as err:
                    log.warning(
                        "ledger not reachable; %d entries wait: %s", len(self._pending_audit), err
                    )
                    self._launcher_audit = None
                    return
                self._pending_audit.pop(0)

    def note_unclean_stop(self, state_path: Path) -> None:
        """A run file left behind means the last launcher never stopped cleanly (SIGKILL, a
        power cut): say so in the ledger at this start, with what the file knew."""
        path = state_path / "run.json"
        try:
            previous = json.loads(path.read_text())
        except FileNotFoundError:
            return
        except (OSError, ValueError) as err:
            previous = {"unreadable": str(err)}
        # A second cell on the same state folder is refused elsewhere (its ports, the job
        # store's lock); a pid here may belong to anything by now, so it proves nothing.
        pid = previous.get("launcher_pid") if isinstance(previous, dict) else None
        written_at = path.stat().st_mtime if path.exists() else 0.0
        log.warning(
            "the last run did not stop cleanly (launcher pid %s); recorded in the ledger", pid
        )
        services = previous.get("services", {}) if isinstance(previous, dict) else {}
        self._pending_audit.append(
            AuditEntryDraft(
                action="launcher.unclean_stop",
                result="recorded",
                parameters={
                    "previous_launcher_pid": pid,
                    "run_file_written_at": round(written_at, 3),
                    "services": sorted(services) if isinstance(services, dict) else [],
                },
            )
        )
