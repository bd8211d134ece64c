"""Child exits are learnt on the event loop, never by a thread per child: in the launcher (a
`cell run --sim`) and in any process that starts children from several loops in turn (pytest).

A watcher thread can run the garbage collector, which then finalizes Cap'n Proto objects off
their loop's thread, and pycapnp aborts the process (cell/_childproc.py)."""

from __future__ import annotations

import asyncio
import os
import sys
import threading

from cell._childproc import watch_children_on_the_loop
from tests.conftest import RunningCell


def _watcher_threads() -> list[str]:
    # asyncio's ThreadedChildWatcher names its threads asyncio-waitpid-N.
    return [t.name for t in threading.enumerate() if "waitpid-" in t.name]


async def _exit_codes_and_threads() -> tuple[list[int | None], list[str]]:
    children = [
        await asyncio.create_subprocess_exec(sys.executable, "-c", f"raise SystemExit({code})")
        for code in (0, 3)
    ]
    sleeper = await asyncio.create_subprocess_exec("sleep", "30")
    threads_while_running = _watcher_threads()  # the sleeper is surely alive now
    sleeper.kill()
    children.append(sleeper)
    codes = [await asyncio.wait_for(child.wait(), 20) for child in children]
    return codes, threads_while_running


def test_children_of_one_loop_after_another_are_reaped_with_their_codes_and_no_thread() -> None:
    watch_children_on_the_loop()
    watch_children_on_the_loop()  # idempotent
    for _ in range(3):  # a new loop each time, as pytest-asyncio runs test after test
        codes, threads = asyncio.run(_exit_codes_and_threads())
        assert codes == [0, 3, -9]
        assert threads == []


def test_the_launcher_of_a_running_cell_runs_no_thread_per_child(
    running_cell: RunningCell,
) -> None:
    info = running_cell.run_info()
    services = info["services"]
    assert isinstance(services, dict) and len(services) >= 7
    tasks = os.listdir(f"/proc/{info['launcher_pid']}/task")
    # Python 3.11's default watcher would add one thread per child: eight here.
    assert len(tasks) < len(services), tasks
