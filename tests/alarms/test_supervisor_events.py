"""Supervisor events become alarms: a service that dies and restarts, a ledger that fails."""

from __future__ import annotations

import asyncio
import os
import signal
import sqlite3
import time

import pytest

from cell import AlarmState, schema
from cell._alarmcaps import AlarmViewClient
from cell._launcher import Launcher
from cell.audit import ledger_paths, search

pytestmark = pytest.mark.timeout(120)


async def _view(launcher: Launcher) -> AlarmViewClient:
    wrapper = await launcher._wrap_grant("web", "alarmView")
    return AlarmViewClient(schema.alarms.AlarmView._new_client(wrapper))


async def _wait_alarm(launcher: Launcher, key: str, timeout_s: float = 10.0) -> object:
    deadline = time.monotonic() + timeout_s
    view = await _view(launcher)
    while time.monotonic() < deadline:
        try:
            found = [a for a in await view.active() if a.key == key]
        except Exception:  # the alarm service may be the one restarting
            view = await _view(launcher)
            found = []
        if found and found[0].state is AlarmState.UNACK_ACTIVE:
            return found[0]
        await asyncio.sleep(0.05)
    raise AssertionError(f"alarm {key} never became active")


async def test_a_killed_service_raises_the_restart_alarm(launcher: Launcher) -> None:
    pid = launcher.statistics()["services"]["jobs"]["pid"]  # type: ignore[index]
    os.kill(pid, signal.SIGKILL)
    alarm = await _wait_alarm(launcher, "supervisor.service_restarted")
    # The operator is told which service it was, not only that one restarted.
    assert alarm.text == "A supervisor service restarted (jobs)"  # type: ignore[attr-defined]


async def test_a_tampered_ledger_raises_the_verify_alarm(launcher: Launcher) -> None:
    paths = ledger_paths(launcher._settings.state_dir)
    await asyncio.sleep(0.2)  # let the first verification at start finish
    with sqlite3.connect(paths.db) as db:
        db.execute("DROP TRIGGER IF EXISTS ledger_no_update")
        db.execute("UPDATE ledger SET person = 'mallory' WHERE seq = 2")
    # The launcher verifies at start and every ten minutes; ask it now as the next period would.
    launcher._spawn(launcher._verify_ledger_forever())
    alarm = await _wait_alarm(launcher, "supervisor.ledger_verify_failed")
    assert alarm.latched  # type: ignore[attr-defined]
    verdicts = [r.result for r in search(paths.db, action_prefix="ledger.verify")]
    assert "failed" in verdicts
