"""The LineWriter: a put never waits, and what it cannot write is counted and reported."""

from __future__ import annotations

import json
import os
import threading
import time

import pytest

from cell._logwriter import LineWriter

pytestmark = pytest.mark.timeout(60)


def _report(count: int) -> str:
    return json.dumps({"msg": f"{count} log lines dropped", "dropped_lines": count})


def test_a_closed_pipe_counts_lines_as_dropped_and_never_raises() -> None:
    read_end, write_end = os.pipe()
    os.close(read_end)  # EPIPE on every write (Python ignores SIGPIPE)
    writer = LineWriter(write_end, _report, close_fd=True)
    writer.start()
    for i in range(100):
        assert writer.put(f'{{"msg": "line {i}"}}') in (True, False)
    writer.close(5)
    stats = writer.statistics()
    assert stats["lines_written"] == 0
    assert stats["lines_dropped"] == 100
    assert str(stats["last_error"]).startswith("BrokenPipeError")


def test_put_returns_at_once_while_the_descriptor_is_stuck() -> None:
    read_end, write_end = os.pipe()
    writer = LineWriter(write_end, _report, queue_bytes=64 * 1024, close_fd=True)
    writer.start()
    started = time.monotonic()
    taken = [
        writer.put(json.dumps({"msg": "x" * 1_000})) for _ in range(10_000)
    ]  # 10 MB into a 64 KiB pipe
    assert time.monotonic() - started < 5  # generous: only proves no put waited on the pipe
    assert not all(taken) and any(taken)
    # The queue drains as soon as someone reads; a report stands wherever lines were dropped.
    reader = threading.Thread(
        target=lambda: chunks.extend(iter(lambda: os.read(read_end, 1 << 16), b""))
    )
    chunks: list[bytes] = []
    reader.start()
    writer.close(10)  # closes the write end once all is written: the reader sees the end
    reader.join(10)
    os.close(read_end)
    entries = [json.loads(line) for line in b"".join(chunks).splitlines()]
    written = [e for e in entries if "dropped_lines" not in e]
    dropped = sum(int(e["dropped_lines"]) for e in entries if "dropped_lines" in e)
    assert len(written) == taken.count(True)
    assert dropped == taken.count(False)
