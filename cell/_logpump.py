"""The launcher's reader of one child's stderr: chunks in, bounded JSON lines out, never stuck.

A child blocks in its next write as soon as nobody reads its pipe, so the pump must go on reading
whatever arrives: it reads chunks (not `readline`, whose 64 KiB limit ends it), splits the lines
itself, and cuts a line past `LINE_BYTES` to a JSON entry with the head and how many bytes were
cut. A line that is not JSON (a traceback, a library's print) becomes one. The lines go to
`LineWriter`s, which never block: what they cannot take in time they drop and count. An error
while handling a chunk is logged once and the pump reads on; only the end of the pipe ends it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from cell._logwriter import LineWriter, flush_forever

log = logging.getLogger("cell.launcher")

LINE_BYTES = 64 * 1024
CHUNK_BYTES = 64 * 1024
# What a cut line keeps (JSON may escape a byte to six characters, and the line stays short).
HEAD_BYTES = 4 * 1024
_LEVEL = re.compile(rb'"level":\s*"([a-z]{1,10})"')


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + "Z"


class LogPump:
    """Reads one child's stderr and hands each line, bounded and as JSON, to its outputs."""

    def __init__(self, name: str, outputs: Sequence[LineWriter]) -> None:
        self._name = name
        self._outputs = tuple(outputs)
        self._line = bytearray()
        self._cut_bytes = 0
        self._lines = 0
        self._cut_lines = 0
        self._wrapped_lines = 0
        self._errors = 0

    async def run(self, stream: asyncio.StreamReader) -> None:
        """Pump until the pipe ends (the child and whatever inherited the pipe are gone)."""
        while True:
            try:
                chunk = await stream.read(CHUNK_BYTES)
            except asyncio.CancelledError:
                raise
            except Exception as err:
                # The transport closed the pipe: the child's writes fail now, they do not block.
                self._failed("its pipe closed", err)
                break
            if not chunk:
                break
            try:
                self.feed(chunk)
            except Exception as err:
                self._failed("a line was lost; it reads on", err)
                self._line.clear()
                self._cut_bytes = 0
        try:
            self.finish()
        except Exception as err:
            self._failed("its last line was lost", err)

    def feed(self, chunk: bytes) -> None:
        """Take a chunk: complete lines go out, the rest waits for its newline."""
        start = 0
        while True:
            end = chunk.find(b"\n", start)
            piece = chunk[start:] if end < 0 else chunk[start:end]
            if self._cut_bytes:
                self._cut_bytes += len(piece)
            else:
                room = LINE_BYTES - len(self._line)
                if len(piece) > room:
                    self._line += piece[:room]
                    self._cut_bytes = len(piece) - room
                else:
                    self._line += piece
            if end < 0:
                return
            try:
                self._emit(bytes(self._line), self._cut_bytes)
            except Exception as err:
                self._failed("a line was lost; it reads on", err)
            self._line.clear()
            self._cut_bytes = 0
            start = end + 1

    def finish(self) -> None:
        """The pipe ended: a last line without its newline goes out as well."""
        if self._line or self._cut_bytes:
            self._emit(bytes(self._line), self._cut_bytes)
            self._line.clear()
            self._cut_bytes = 0

    def statistics(self) -> dict[str, object]:
        """Lines pumped, cut and wrapped, and errors survived."""
        return {
            "lines": self._lines,
            "cut_lines": self._cut_lines,
            "wrapped_lines": self._wrapped_lines,
            "errors": self._errors,
        }

    def _emit(self, raw: bytes, cut_bytes: int) -> None:
        raw = raw.rstrip(b"\r")
        if not raw and not cut_bytes:
            return
        self._lines += 1
        text = raw.decode("utf-8", "replace")
        if not cut_bytes and not _is_json_object(text):
            # A crash traceback or a library print: keep it, as a JSON line.
            self._wrapped_lines += 1
            wrapped = json.dumps(
                {"ts": _now(), "service": self._name, "level": "error", "msg": text}
            )
            if len(wrapped) <= LINE_BYTES:
                text = wrapped
            else:
                cut_bytes, raw = len(raw) - HEAD_BYTES, raw[:HEAD_BYTES]
        if cut_bytes:
            self._cut_lines += 1
            level = _LEVEL.search(raw[:400])
            text = json.dumps(
                {
                    "ts": _now(),
                    "service": self._name,
                    "level": level.group(1).decode() if level else "error",
                    "logger": "cell.launcher",
                    "msg": f"a log line of {len(raw) + cut_bytes} bytes, cut to its first "
                    f"{min(len(raw), HEAD_BYTES)}",
                    "head": raw[:HEAD_BYTES].decode("utf-8", "replace"),
                    "cut_bytes": len(raw) + cut_bytes - min(len(raw), HEAD_BYTES),
                }
            )
        for output in self._outputs:
            output.put(text)

    def _failed(self, outcome: str, err: Exception) -> None:
        self._errors += 1
        if self._errors == 1:
            log.error(
                "the log pump of %s failed (%s): %s: %s",
                self._name,
                outcome,
                type(err).__name__,
                err,
            )


def _is_json_object(text: str) -> bool:
    if not text.startswith("{"):
        return False
    try:
        return isinstance(json.loads(text), dict)
    except ValueError:
        return False


class ChildLogs:
    """The launcher's log plumbing: one pump per child, into the child's log file
    (`<log_dir>/<name>.jsonl`) and the launcher's standard output, each a LineWriter."""

    def __init__(self, log_dir: Path) -> None:
        self._log_dir = log_dir
        self._stdout: LineWriter | None = None
        self._files: dict[str, LineWriter] = {}
        self._pumps: set[asyncio.Task[None]] = set()
        self._flusher: asyncio.Future[None] | None = None

    def start(self) -> None:
        """Open the launcher's standard output."""
        self._stdout = LineWriter(
            1, dropped_report("the launcher's standard output"), name="stdout"
        )
        self._stdout.start()
        # What an output could not take at once goes out as soon as it can, line or no line.
        self._flusher = asyncio.ensure_future(flush_forever(self._writers))

    def _writers(self) -> list[LineWriter]:
        return [*self._files.values(), *([self._stdout] if self._stdout else [])]

    def follow(self, name: str, stderr: asyncio.StreamReader) -> None:
        """Pump one child's stderr (a restarted service appends to the same file)."""
        output = self._files.get(name)
        if output is None:
            path = self._log_dir / f"{name}.jsonl"
            fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o600)
            output = LineWriter(
                fd, dropped_report(f"the log file {path}"), name=name, close_fd=True
            )
            output.start()
            self._files[name] = output
        outputs = [output, *([self._stdout] if self._stdout else [])]
        pump = asyncio.ensure_future(LogPump(name, outputs).run(stderr))
        self._pumps.add(pump)
        pump.add_done_callback(self._pumps.discard)

    async def drain(self, timeout_s: float) -> None:
        """Let the pumps read their pipes to the end, for up to `timeout_s`, then stop them."""
        if self._pumps:
            # A pipe still open after its process is gone is held by something it started.
            await asyncio.wait(set(self._pumps), timeout=timeout_s)
        for pump in list(self._pumps):
            pump.cancel()

    def close(self, timeout_s: float) -> None:
        """Write what the outputs hold, for up to `timeout_s` in all."""
        if self._flusher is not None:
            self._flusher.cancel()
        deadline = time.monotonic() + timeout_s
        for writer in self._writers():
            writer.close(max(0.0, deadline - time.monotonic()))


def dropped_report(where: str) -> Callable[[int], str]:
    """The JSON line a launcher output writes where it had to drop lines."""

    def report(count: int) -> str:
        return json.dumps(
            {
                "ts": _now(),
                "service": "launcher",
                "level": "warning",
                "logger": "cell.launcher",
                "msg": f"{count} log lines dropped: {where} did not take them in time",
                "dropped_lines": count,
            }
        )

    return report
