"""What every child process of the launcher shares: it dies with the launcher, and its exit is
waited on by itself, not by the end of its pipes."""

from __future__ import annotations

import asyncio
import ctypes
import signal
import time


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
