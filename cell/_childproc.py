"""What every child process of the launcher shares: it dies with the launcher, and its exit is
waited on by itself, not by the end of its pipes, and on the event loop, not by a thread."""

from __future__ import annotations

import asyncio
import ctypes
import os
import signal
import time
import warnings
from collections.abc import Callable


class _PidfdOnRunningLoop(asyncio.AbstractChildWatcher):
    """Child exits learnt through a pidfd read on the loop that started the child: no thread,
    and any loop of the process (pytest runs a new one per test; Python 3.11's own
    PidfdChildWatcher is bound to a single loop)."""

    def __init__(self) -> None:
        self._watched: dict[int, tuple[asyncio.AbstractEventLoop, int]] = {}

    def __enter__(self) -> _PidfdOnRunningLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def is_active(self) -> bool:
        return True

    def close(self) -> None:
        for pid in list(self._watched):
            self.remove_child_handler(pid)

    def attach_loop(self, loop: asyncio.AbstractEventLoop | None) -> None:
        return None  # it follows the running loop of each start instead

    def add_child_handler(self, pid: int, callback: Callable[..., object], *args: object) -> None:
        loop = asyncio.get_running_loop()
        pidfd = os.pidfd_open(pid)
        self._watched[pid] = (loop, pidfd)
        loop.add_reader(pidfd, self._reap, pid, callback, args)

    def remove_child_handler(self, pid: int) -> bool:
        watched = self._watched.pop(pid, None)
        if watched is None:
            return False
        loop, pidfd = watched
        if not loop.is_closed():
            loop.remove_reader(pidfd)
        os.close(pidfd)
        return True

    def _reap(self, pid: int, callback: Callable[..., object], args: tuple[object, ...]) -> None:
        self.remove_child_handler(pid)
        try:
            _, status = os.waitpid(pid, 0)
            returncode = os.waitstatus_to_exitcode(status)
        except ChildProcessError:
            returncode = 255  # reaped elsewhere; asyncio's own watchers answer the same
        callback(pid, returncode, *args)


def watch_children_on_the_loop() -> None:
    """Have asyncio learn of child exits through a pidfd on the event loop (as Python 3.12
    does by default), instead of Python 3.11's one thread per child.

    Those threads can run the garbage collector, which then finalizes Cap'n Proto objects off
    their event loop's thread, and pycapnp aborts the whole process (seen in CI: "Fatal Python
    error: Aborted ... Garbage-collecting" in the start of a ThreadedChildWatcher thread).
    Idempotent; a kernel without pidfd_open (before Linux 5.3) keeps the default.
    """
    if not hasattr(os, "pidfd_open"):
        return
    with warnings.catch_warnings():
        # Child watchers are deprecated from 3.12 on, where this is how asyncio works anyway.
        warnings.simplefilter("ignore", DeprecationWarning)
        policy = asyncio.get_event_loop_policy()
        if isinstance(policy.get_child_watcher(), _PidfdOnRunningLoop):
            return
        policy.set_child_watcher(_PidfdOnRunningLoop())


def die_with_parent() -> None:
    """In the child before exec: SIGKILL it when the launcher dies, even by SIGKILL."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, signal.SIGKILL)


async def exited(process: asyncio.subprocess.Process, timeout_s: float) -> bool:
    """Whether the process exited within `timeout_s` (its returncode is set once reaped)."""
    deadline = time.monotonic() + timeout_s
    while process.returncode is None:
        if time.monotonic() >= deadline:
            return False
        await asyncio.sleep(0.02)
    return True
