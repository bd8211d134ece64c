"""A log output that never makes its caller wait, and uses no thread: lines go to a file
descriptor only as far as it takes them now.

Whoever logs (a service's event loop, the launcher's log pump) hands a line to `LineWriter.put`,
which appends it to a bounded in-memory queue and writes from the queue what the descriptor
takes without waiting: before each piece of at most `PIECE_BYTES` it polls the descriptor for
room, with no timeout, and what does not go out waits for the next `put` (or `flush`). When the
descriptor does not take the lines in time (a pipe nobody reads, a terminal on hold) the queue
fills and further lines are dropped and counted, and the count is written, as a line of its own,
where the dropped lines would have been. A write that fails (EPIPE, ENOSPC) counts its lines as
dropped the same way.

Why no thread: the processes that log hold Cap'n Proto objects, which must be destroyed on
their event loop's thread. Python's cyclic garbage collector runs in whichever thread happens
to allocate when it is due, so a writer thread could finalize a capability in the wrong thread,
and KJ aborts the process (seen once in the suite, "Fatal Python error: Aborted" while
garbage-collecting in another thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable

# What may wait in memory before lines are dropped: a few seconds of a busy service.
QUEUE_BYTES = 4 * 1024 * 1024
# One write(2) at most this big, after a poll said there is room: a pipe with room takes a page.
PIECE_BYTES = 4096
# How often an owner's event loop flushes what waited (`flush_forever`): a quiet process's last
# lines do not wait for its next line.
FLUSH_EVERY_S = 0.1


class _Report(bytes):
    """A line of ours that reports dropped lines (not itself a line that was logged)."""

    __slots__ = ()


class _Dropped:
    """A place in the queue where lines were dropped, and how many."""

    __slots__ = ("count",)

    def __init__(self, count: int) -> None:
        self.count = count


class LineWriter:
    """Writes lines to a descriptor as far as it takes them now; `put` never blocks."""

    def __init__(
        self,
        fd: int,
        report_dropped: Callable[[int], str],
        *,
        name: str = "log",
        queue_bytes: int = QUEUE_BYTES,
        close_fd: bool = False,
    ) -> None:
        self._fd = fd
        self._report_dropped = report_dropped
        self._name = name
        self._queue_bytes = queue_bytes
        self._close_fd = close_fd
        self._queue: deque[bytes | _Dropped] = deque()
        self._queued_bytes = 0
        # The part of the head line already written (a line may go out in pieces).
        self._head_sent = 0
        self._started = False
        self._closed = False
        self._lines_written = 0
        self._lines_dropped = 0
        self._write_errors = 0
        self._last_error = ""
        # Log calls from other threads (an executor's) come through the logging handler's own
        # lock; this one keeps the queue whole whoever calls.
        self._lock = threading.RLock()

    def start(self) -> None:
        """Start writing (lines put before wait in the queue). Idempotent."""
        with self._lock:
            self._started = True
            self._flush(0.0)

    def put(self, line: str | bytes) -> bool:
        """Queue one line (a newline is added) and write what the descriptor takes now; False
        when it was dropped (the queue is full)."""
        data = line.encode("utf-8", "backslashreplace") if isinstance(line, str) else line
        if not data.endswith(b"\n"):
            data += b"\n"
        with self._lock:
            if self._closed or self._queued_bytes + len(data) > self._queue_bytes:
                self._count_dropped(1)
                self._flush(0.0)
                return False
            self._queue.append(data)
            self._queued_bytes += len(data)
            self._flush(0.0)
            return True

    def flush(self, timeout_s: float = 0.0) -> bool:
        """Write queued lines while the descriptor takes them (waiting up to `timeout_s` for
        room each time, 0: not at all); True when the queue is empty."""
        with self._lock:
            return self._flush(timeout_s)

    def _flush(self, timeout_s: float) -> bool:
        if not self._started:
            return not self._queue
        deadline = time.monotonic() + timeout_s
        while self._queue:
            item = self._queue[0]
            if isinstance(item, _Dropped):
                report = self._dropped_line(item.count)
                self._queue[0] = report
                self._queued_bytes += len(report)
                continue
            wait_s = max(0.0, deadline - time.monotonic()) if timeout_s else 0.0
            if not self._has_room(wait_s):
                return False
            piece = memoryview(item)[self._head_sent : self._head_sent + PIECE_BYTES]
            try:
                written = os.write(self._fd, piece)
            except BlockingIOError:
                return False
            except OSError as err:
                self._write_failed(err)
                continue
            self._head_sent += written
            if self._head_sent >= len(item):
                self._queue.popleft()
                self._queued_bytes -= len(item)
                self._head_sent = 0
                if not isinstance(item, _Report):
                    self._lines_written += 1
        return True

    def close(self, timeout_s: float = 2.0) -> None:
        """Write what is queued for up to `timeout_s`, then stop; what is left is dropped."""
        with self._lock:
            if self._closed:
                return
            self._started = True
            self._flush(timeout_s)
            self._closed = True
            self._lines_dropped += sum(
                1
                for item in self._queue
                if isinstance(item, bytes) and not isinstance(item, _Report)
            )
            self._queue.clear()
            self._queued_bytes = 0
            if self._close_fd:
                with contextlib.suppress(OSError):
                    os.close(self._fd)

    def statistics(self) -> dict[str, object]:
        """Lines written and dropped so far, and the last write error."""
        with self._lock:
            return self._statistics()

    def _statistics(self) -> dict[str, object]:
        return {
            "lines_written": self._lines_written,
            "lines_dropped": self._lines_dropped,
            "queued_bytes": self._queued_bytes,
            "write_errors": self._write_errors,
            "last_error": self._last_error,
        }

    # ------------------------------------------------------------------ writing

    def _has_room(self, wait_s: float) -> bool:
        poller = select.poll()
        poller.register(self._fd, select.POLLOUT)
        try:
            events = poller.poll(round(wait_s * 1000))
        except OSError:
            return True  # let the write say what is wrong
        return bool(events)

    def _count_dropped(self, count: int) -> None:
        self._lines_dropped += count
        last = self._queue[-1] if self._queue else None
        if isinstance(last, _Dropped):
            last.count += count
        else:
            self._queue.append(_Dropped(count))

    def _dropped_line(self, count: int) -> bytes:
        try:
            text = self._report_dropped(count)
        except Exception:  # the report must never stop the writer
            text = f'{{"level": "warning", "msg": "{count} log lines dropped"}}'
        return _Report(text.encode("utf-8", "backslashreplace") + b"\n")

    def _write_failed(self, err: OSError) -> None:
        # The line that did not go out is dropped, and said so in the next line that does.
        self._write_errors += 1
        self._last_error = f"{type(err).__name__}: {err}"
        item = self._queue.popleft()
        self._head_sent = 0
        assert isinstance(item, bytes)
        self._queued_bytes -= len(item)
        if isinstance(item, _Report):
            return  # a report that cannot be written is not itself a dropped line
        self._lines_dropped += 1
        head = self._queue[0] if self._queue else None
        if isinstance(head, _Dropped):
            head.count += 1
        else:
            self._queue.appendleft(_Dropped(1))


async def flush_forever(writers: Callable[[], list[LineWriter]]) -> None:
    """Flush `writers()` every `FLUSH_EVERY_S` from the caller's event loop, until cancelled."""
    while True:
        await asyncio.sleep(FLUSH_EVERY_S)
        for writer in writers():
            writer.flush()
