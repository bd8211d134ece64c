"""A log output that never makes its caller wait: lines go to a file descriptor from a thread.

Whoever logs (a service's event loop, the launcher's log pump) hands a line to `LineWriter.put`,
which only appends it to a bounded in-memory queue. A thread of its own writes the queue to the
descriptor. When the descriptor does not take the lines in time (a pipe nobody reads, a full
disk, a terminal on hold) the queue fills and further lines are dropped and counted, and the
count is written, as a line of its own, where the dropped lines would have been. A write that
fails (EPIPE, ENOSPC) counts its lines as dropped the same way.
"""

from __future__ import annotations

import os
import threading
from collections import deque
from collections.abc import Callable

# What may wait in memory before lines are dropped: a few seconds of a busy service.
QUEUE_BYTES = 4 * 1024 * 1024
# One write(2) at most this big, so a batch of queued lines goes out in few system calls.
BATCH_BYTES = 256 * 1024


class _Dropped:
    """A place in the queue where lines were dropped, and how many."""

    __slots__ = ("count",)

    def __init__(self, count: int) -> None:
        self.count = count


class LineWriter:
    """Writes lines to a descriptor from its own thread; `put` never blocks."""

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
        self._changed = threading.Condition()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._lines_written = 0
        self._lines_dropped = 0
        self._write_errors = 0
        self._last_error = ""
        # Lines lost in a failed write: reported at the head of the next batch.
        self._lost_in_writes = 0

    def start(self) -> None:
        """Start the writing thread (lines put before wait in the queue). Idempotent."""
        with self._changed:
            if self._thread is not None:
                return
            self._thread = threading.Thread(
                target=self._run, name=f"log-writer-{self._name}", daemon=True
            )
            self._thread.start()

    def put(self, line: str | bytes) -> bool:
        """Queue one line (a newline is added); False when it was dropped (the queue is full)."""
        data = line.encode("utf-8", "backslashreplace") if isinstance(line, str) else line
        if not data.endswith(b"\n"):
            data += b"\n"
        with self._changed:
            if self._closing or self._queued_bytes + len(data) > self._queue_bytes:
                self._count_dropped_locked(1)
                return False
            self._queue.append(data)
            self._queued_bytes += len(data)
            self._changed.notify()
        return True

    def close(self, timeout_s: float = 2.0) -> None:
        """Write what is queued for up to `timeout_s`, then stop; what is left is dropped."""
        self.start()
        with self._changed:
            self._closing = True
            self._changed.notify()
        assert self._thread is not None
        self._thread.join(timeout_s)
        if not self._thread.is_alive() and self._close_fd:
            os.close(self._fd)

    def statistics(self) -> dict[str, object]:
        """Lines written and dropped so far, and the last write error."""
        with self._changed:
            return {
                "lines_written": self._lines_written,
                "lines_dropped": self._lines_dropped,
                "queued_bytes": self._queued_bytes,
                "write_errors": self._write_errors,
                "last_error": self._last_error,
            }

    # ------------------------------------------------------------------ the thread

    def _count_dropped_locked(self, count: int) -> None:
        self._lines_dropped += count
        last = self._queue[-1] if self._queue else None
        if isinstance(last, _Dropped):
            last.count += count
        else:
            self._queue.append(_Dropped(count))

    def _run(self) -> None:
        while True:
            with self._changed:
                while not self._queue and not self._closing:
                    self._changed.wait()
                if not self._queue:
                    return
                batch = self._take_locked()
            self._write(batch)

    def _take_locked(self) -> list[bytes]:
        batch: list[bytes] = []
        size = 0
        if self._lost_in_writes:
            batch.append(self._dropped_line(self._lost_in_writes))
            self._lost_in_writes = 0
        while self._queue and size < BATCH_BYTES:
            item = self._queue.popleft()
            if isinstance(item, _Dropped):
                batch.append(self._dropped_line(item.count))
                continue
            self._queued_bytes -= len(item)
            batch.append(item)
            size += len(item)
        return batch

    def _dropped_line(self, count: int) -> bytes:
        try:
            text = self._report_dropped(count)
        except Exception:  # the report must never stop the writer
            text = f'{{"level": "warning", "msg": "{count} log lines dropped"}}'
        return text.encode("utf-8", "backslashreplace") + b"\n"

    def _write(self, batch: list[bytes]) -> None:
        data = memoryview(b"".join(batch))
        try:
            while data:
                written = os.write(self._fd, data)
                data = data[written:]
        except OSError as err:
            # What did not go out is dropped, and said so in the next line that does.
            with self._changed:
                self._write_errors += 1
                self._last_error = f"{type(err).__name__}: {err}"
                lost = max(1, bytes(data).count(b"\n"))
                self._lines_dropped += lost
                self._lost_in_writes += lost
            return
        with self._changed:
            self._lines_written += len(batch)
