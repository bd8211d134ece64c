"""`cell run`: the launcher in the foreground until a signal, and the exit status it ends with.

The first SIGTERM or SIGINT stops the cell within STOP_BOUND_S whatever a child does (SIGKILL for
what is left); a second one SIGKILLs at once. The exit status says how it ended. What the launcher
says itself goes to its stderr through a LineWriter, so even a stalled terminal or journal cannot
hold up the log pumps or the stop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal

import capnp

from cell._config import Settings
from cell._launcher import REAP_S, Launcher, LaunchError
from cell._logging import cut
from cell._logwriter import LineWriter

# `cell run`'s exit status: a clean stop, a cell that could not start, and a stop that had to
# SIGKILL (a child that did not stop within its grace or the bound, or a second signal).
# 2 is a usage or configuration error (`cell._cli`).
EXIT_OK = 0
EXIT_LAUNCH_FAILED = 1
EXIT_KILLED = 3


class _ConsoleHandler(logging.Handler):
    """The launcher's own warnings as plain lines on its stderr, through a LineWriter."""

    def __init__(self, console: LineWriter) -> None:
        super().__init__(logging.WARNING)
        self._console = console

    def emit(self, record: logging.LogRecord) -> None:
        """Queue the message; never waits for stderr."""
        try:
            self._console.put(cut(record.getMessage(), 4_000))
        except Exception:
            self._console.put(f"cell run: a log record of {record.name} could not be formatted")


async def run_until_signalled(settings: Settings) -> int:
    """`cell run`: bring the cell up, print where it is, and run until SIGINT/SIGTERM.

    The first signal stops the cell gracefully within STOP_BOUND_S (SIGKILL for what is left),
    a second one SIGKILLs at once. Returns EXIT_OK, EXIT_LAUNCH_FAILED or EXIT_KILLED."""
    # Even our own stderr may stall (a terminal on hold, a pipe nobody reads): we must still
    # pump the children's logs and stop on time, so what we say goes through a LineWriter too.
    console = LineWriter(2, lambda n: f"cell run: {n} lines of ours dropped", name="stderr")
    console.start()
    handler = _ConsoleHandler(console)
    logging.getLogger().addHandler(handler)
    launcher = Launcher(settings)
    stop = asyncio.Event()
    signals = 0

    def on_signal() -> None:
        nonlocal signals
        signals += 1
        if signals > 1:
            console.put("cell run: a second signal: SIGKILL every process left")
            launcher.kill_now()
        stop.set()

    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, on_signal)
    starting = asyncio.ensure_future(launcher.__aenter__())
    stopped = asyncio.ensure_future(stop.wait())
    code = EXIT_OK
    try:
        await asyncio.wait({starting, stopped}, return_when="FIRST_COMPLETED")
        if not starting.done():
            console.put("stopping the cell before it was ready ...")
            starting.cancel()  # its clean-up stops what was started, within the same bound
            with contextlib.suppress(asyncio.CancelledError, LaunchError):
                await starting
        else:
            starting.result()
            console.put(
                f"cell ready in {launcher.ready_after_s:.1f} s: console "
                f"{'https' if settings.web_tls_cert else 'http'}://{settings.web_host}:"
                f"{settings.web_port}/  (not a safety function; Ctrl-C stops everything)"
            )
            await stopped
            console.put("stopping the cell ...")
            await launcher.aclose()
    except LaunchError as err:
        console.put(f"cell run: {err}")
        code = EXIT_LAUNCH_FAILED
    finally:
        stopped.cancel()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(signum)
        if launcher.killed:
            console.put(
                f"cell run: stopped, but SIGKILLed {', '.join(launcher.killed)}: they did not "
                f"stop in time (exit status {EXIT_KILLED})"
            )
            code = code or EXIT_KILLED
        logging.getLogger().removeHandler(handler)
        console.close(REAP_S)
    return code


def run_cell(settings: Settings) -> int:
    """Run the cell in this process until signalled; returns the exit status."""
    return int(asyncio.run(capnp.run(run_until_signalled(settings))))
