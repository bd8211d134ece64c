"""The alarms service process, for now: each safety reason shows as an active critical alarm.

The ISA-18.2 engine (states, shelving, journal, KPIs) comes with its own issue; until then the
alarm view mirrors the safety snapshot so that nothing abnormal goes unseen.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator
from typing import Any

from cell import (
    Exports,
    Feed,
    SafetySnapshot,
    ServiceContext,
    mirror_safety,
    schema,
    unknown_safety,
)

log = logging.getLogger(__name__)


class _View(schema.alarms.AlarmView.Server):  # type: ignore[misc]
    def __init__(self, safety: Feed[SafetySnapshot]) -> None:
        self._safety = safety

    async def active(self, _context: Any, **_: Any) -> None:
        snapshot = self._safety.latest
        alarms = _context.results.init("alarms", len(snapshot.reasons))
        for alarm, reason in zip(alarms, snapshot.reasons, strict=True):
            alarm.key = f"safety.{reason.value}"
            alarm.text = reason.text
            alarm.priority = "critical"
            alarm.state = "unackActive"
            alarm.sinceNs = snapshot.taken_at_ns

    async def journal(self, query: Any, _context: Any, **_: Any) -> None:
        _context.results.init("entries", 0)

    async def kpis(self, _context: Any, **_: Any) -> None:
        _context.results.init("kpis")

    async def subscribe(self, sink: Any, _context: Any, **_: Any) -> None:
        raise PermissionError("alarm subscriptions are not available in this version")


class _Actions(schema.alarms.AlarmActions.Server):  # type: ignore[misc]
    async def act(
        self,
        key: str,
        action: Any,
        actor: Any,
        comment: str,
        durationS: int,
        _context: Any,
        **_: Any,
    ) -> None:
        _context.results.done = False
        _context.results.reason = "alarm actions are not available in this version"


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Mirror safety and serve the alarm view."""
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    context.tasks.create_task(mirror_safety(context.grants, safety, context.clock))
    yield Exports(servers={"alarmView": _View(safety), "alarmActions": _Actions()})
