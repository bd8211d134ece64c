"""Supervisor events: what the launcher tells the alarm service is in force.

A service that restarted raises an event for RESTART_EVENT_HOLD_S after it is back (one more per
service, so the alarm can name it), and a ledger that failed verification raises one that stays.
The alarm service turns them into alarms; while it is itself down they wait here and are sent
again when it is back. The ledger is verified at start and every LEDGER_VERIFY_PERIOD_S.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from cell._alarmcaps import SupervisorEventsClient
from cell._authority import AUDIT
from cell._launcher_host import Instance
from cell._launcher_ledger import LedgerQueue

log = logging.getLogger("cell.launcher")

# How long the "service restarted" alarm condition stays in force after the service is back.
RESTART_EVENT_HOLD_S = 10.0
# How often the launcher has the ledger verified (also once at start).
LEDGER_VERIFY_PERIOD_S = 600.0
ALARMS = "alarms"
EVENT_SERVICE_RESTARTED = "supervisor.service_restarted"
EVENT_LEDGER_VERIFY_FAILED = "supervisor.ledger_verify_failed"


class SupervisorEvents:
    """The supervisor events in force, and their delivery to the alarm service."""

    def __init__(
        self,
        instances: dict[str, Instance],
        up: dict[str, asyncio.Event],
        ledger: LedgerQueue,
        stopping: Callable[[], bool],
    ) -> None:
        self._instances = instances
        self._up = up
        self._ledger = ledger
        self._stopping = stopping
        # Supervisor events in force, for the alarm service: restarting services, verify failures.
        self._restarting: set[str] = set()
        self._ledger_failed = False

    async def restarted(self, name: str) -> None:
        """Raise the restart event for `name`, which died and is being restarted."""
        self._restarting.add(name)
        await self.push()

    def _events(self) -> frozenset[str]:
        events = set()
        if self._restarting:
            events.add(EVENT_SERVICE_RESTARTED)
            # One more event per service, so the alarm can say which ones.
            events.update(f"{EVENT_SERVICE_RESTARTED}:{name}" for name in self._restarting)
        if self._ledger_failed:
            events.add(EVENT_LEDGER_VERIFY_FAILED)
        return frozenset(events)

    async def push(self) -> None:
        """Tell the alarm service which events are in force, if it is up."""
        # The alarm service turns these into alarms; while it is itself down they wait here and
        # are sent again when it is back.
        alarms = self._instances.get(ALARMS)
        if alarms is None or not self._up[ALARMS].is_set():
            return
        try:
            await SupervisorEventsClient(alarms.exports["supervisorEvents"]).set(self._events())
        except Exception as err:
            log.warning("could not tell the alarm service about supervisor events: %s", err)

    async def end_restart_event(self, name: str) -> None:
        """End the restart event for `name` once it has been back for the hold time."""
        await asyncio.sleep(RESTART_EVENT_HOLD_S)
        instance = self._instances.get(name)
        if instance is not None and self._up[name].is_set():
            self._restarting.discard(name)
            await self.push()

    async def verify_ledger_forever(self) -> None:
        """Have the ledger verified now and every period; a failure raises its event."""
        while not self._stopping():
            audit = self._instances.get(AUDIT)
            if audit is not None and self._up[AUDIT].is_set():
                try:
                    report = (await audit.exports["auditReader"].verify()).report
                except Exception as err:
                    log.warning("ledger verification could not run: %s", err)
                else:
                    ok, reason = bool(report.ok), str(report.reason)
                    await self._ledger.record(
                        "ledger.verify",
                        "ok" if ok else "failed",
                        {"entries": int(report.entries), "reason": reason},
                    )
                    if not ok and not self._ledger_failed:
                        log.error("the audit ledger failed verification: %s", reason)
                        self._ledger_failed = True
                        await self.push()
            await asyncio.sleep(LEDGER_VERIFY_PERIOD_S)
