"""Structured logs: one JSON object a line, each with the service name, bounded in length.

Much of what a service logs comes from its peers: a job order ID, a user name, a certificate's
subject, an exception that quotes a request. Every such field is cut here, whoever made the
record (our code, asyncua, uvicorn): each argument of the message, the message itself, each
`extra=` value and the exception text, and the whole line once more, so no call site has to
remember and no line is longer than `LINE_CHARS`. A cut says so where it happened:
"…[cut 998000 chars]".

The lines go out through a `cell._logwriter.LineWriter`: a log call writes only what the pipe to
the launcher takes at once (no thread: see that module why), the rest waits in a bounded queue,
and a line that finds the queue full is dropped and counted.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Mapping
from typing import Any

from cell._logwriter import LineWriter

# A peer-controlled value (an argument, an `extra=` string) keeps this many characters.
FIELD_CHARS = 2_000
# The formatted message, the exception text.
MESSAGE_CHARS = 8_000
EXC_CHARS = 16_000
# A whole line, as written (ASCII: JSON escapes the rest). The launcher cuts at 64 KiB.
LINE_CHARS = 32_000
# Containers in `extra=` values: this many items, this deep.
ITEMS = 50
DEPTH = 3
# When a line is still too long (many fields, each below its cap): every string this long.
SHORT_CHARS = 500

_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {
    "message",
    "asctime",
    "color_message",  # uvicorn's ANSI-coloured duplicate of msg
}


def cut(text: str, limit: int) -> str:
    """`text`, or its first `limit` characters marked with how many were cut."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}…[cut {len(text) - limit} chars]"


def cut_middle(text: str, limit: int) -> str:
    """`text`, or its head and tail (a traceback's last line names the error) around a mark."""
    if len(text) <= limit:
        return text
    half = limit // 2
    return f"{text[:half]}…[cut {len(text) - 2 * half} chars]…{text[-half:]}"


def _text_of(value: object, use_repr: bool = False) -> str:
    try:
        return repr(value) if use_repr else str(value)
    except Exception as err:  # a str() that raises must not lose the record
        return f"<{type(value).__name__} that cannot be shown: {type(err).__name__}>"


class _Bounded:
    """An argument of a log message whose str() and repr() are cut."""

    __slots__ = ("_limit", "_value")

    def __init__(self, value: object, limit: int) -> None:
        self._value = value
        self._limit = limit

    def __str__(self) -> str:
        return cut(_text_of(self._value), self._limit)

    def __repr__(self) -> str:
        return cut(_text_of(self._value, use_repr=True), self._limit)


def _argument(value: object, limit: int) -> object:
    # Numbers stay numbers, for %d and %.3f; a number too big to print is shown by its size.
    if isinstance(value, int) and value.bit_length() > 1_000:
        return f"<int of {value.bit_length()} bits>"
    if value is None or isinstance(value, int | float):
        return value
    if isinstance(value, str):
        return cut(value, limit)
    return _Bounded(value, limit)


def bounded(value: object, limit: int = FIELD_CHARS, depth: int = 0) -> object:
    """A JSON-ready copy of an `extra=` value with every string cut and containers capped."""
    if isinstance(value, str):
        return cut(value, limit)
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, int):
        return value if value.bit_length() <= 64 else f"<int of {value.bit_length()} bits>"
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if depth < DEPTH and isinstance(value, Mapping):
        items = list(value.items())
        kept: dict[str, object] = {
            cut(_text_of(key), 200): bounded(item, limit, depth + 1) for key, item in items[:ITEMS]
        }
        if len(items) > ITEMS:
            kept["…"] = f"[cut {len(items) - ITEMS} items]"
        return kept
    if depth < DEPTH and isinstance(value, list | tuple | set | frozenset):
        listed = list(value)
        out = [bounded(item, limit, depth + 1) for item in listed[:ITEMS]]
        if len(listed) > ITEMS:
            out.append(f"…[cut {len(listed) - ITEMS} items]")
        return out
    if isinstance(value, bytes | bytearray | memoryview):
        data = bytes(value[: limit // 4])
        shown = repr(data)
        return shown if len(value) <= len(data) else f"{shown}…[cut {len(value) - len(data)} bytes]"
    return cut(_text_of(value), limit)


def message_of(record: logging.LogRecord, limit: int = FIELD_CHARS) -> str:
    """The record's message, each argument cut to `limit` before it is put in."""
    msg = record.msg if isinstance(record.msg, str) else _text_of(record.msg)
    args = record.args
    if not args:
        return msg
    bounded_args: object
    if isinstance(args, Mapping):
        bounded_args = {key: _argument(value, limit) for key, value in args.items()}
    else:
        bounded_args = tuple(_argument(value, limit) for value in args)
    try:
        return msg % bounded_args
    except Exception:
        pass
    try:
        return msg % args  # e.g. a %d given an int-like object
    except Exception:
        return f"{msg} (arguments that do not fit it: {cut(_text_of(args, True), limit)})"


def exception_text(text: str, limit: int = EXC_CHARS) -> str:
    """A traceback with each line cut, then head and tail kept."""
    lines = [cut(line, FIELD_CHARS) for line in text.splitlines()]
    return cut_middle("\n".join(lines), limit)


class JsonLineFormatter(logging.Formatter):
    """Formats a record as one bounded JSON line; extra fields given with `extra=` are kept."""

    def __init__(self, service: str) -> None:
        super().__init__()
        self._service = service

    def format(self, record: logging.LogRecord) -> str:
        """One line of JSON, at most LINE_CHARS long."""
        head = self._head(record)
        entry: dict[str, object] = {
            **head,
            "msg": cut(message_of(record, FIELD_CHARS), MESSAGE_CHARS),
        }
        extras = {k: v for k, v in vars(record).items() if k not in _STANDARD and k[:1] != "_"}
        for key, value in extras.items():
            entry[key] = bounded(value)
        exc = ""
        if record.exc_info:
            exc = exception_text(self.formatException(record.exc_info))
            entry["exc"] = exc
        elif record.exc_text:
            exc = exception_text(record.exc_text)
            entry["exc"] = exc
        line = json.dumps(entry, default=str)
        if len(line) <= LINE_CHARS:
            return line
        # Too long as a whole (many fields, or text that JSON escapes to six characters each):
        # every string much shorter, and the line says how long it was.
        entry = {**head, "msg": cut(message_of(record, SHORT_CHARS), SHORT_CHARS * 2)}
        for key, value in list(extras.items())[:ITEMS]:
            entry[key] = bounded(value, SHORT_CHARS, DEPTH - 1)
        if exc:
            entry["exc"] = cut_middle(exc, SHORT_CHARS * 4)
        entry["line_cut"] = f"this line was {len(line)} chars"
        shorter = json.dumps(entry, default=str)
        if len(shorter) <= LINE_CHARS:
            return shorter
        return json.dumps(
            {
                **head,
                "msg": cut(message_of(record, SHORT_CHARS), SHORT_CHARS),
                "line_cut": f"this line was {len(line)} chars",
            }
        )

    def _head(self, record: logging.LogRecord) -> dict[str, object]:
        return {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "service": self._service,
            "level": cut(str(record.levelname), 20).lower(),
            "logger": cut(str(record.name), 200),
        }


class QueuedLineHandler(logging.Handler):
    """Formats a record in the caller's thread and hands the line to a LineWriter."""

    def __init__(self, writer: LineWriter) -> None:
        super().__init__()
        self.writer = writer

    def emit(self, record: logging.LogRecord) -> None:
        """Queue the record's line; a full queue drops it (counted), nothing waits."""
        try:
            line = self.format(record)
        except Exception as err:  # never raise into the code that logged
            line = json.dumps(
                {
                    "level": "error",
                    "logger": "cell.logging",
                    "msg": f"a log record of {cut(str(record.name), 200)} could not be "
                    f"formatted: {type(err).__name__}",
                }
            )
        self.writer.put(line)

    def close(self) -> None:
        """Write what is queued (for at most 2 s: the pipe may be stuck), then stop."""
        self.writer.close(2.0)
        super().close()


def dropped_report(service: str) -> Any:
    """The line a service's writer puts where it had to drop lines."""

    def report(count: int) -> str:
        return json.dumps(
            {
                "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + ".000Z",
                "service": service,
                "level": "warning",
                "logger": "cell.logging",
                "msg": f"{count} log lines dropped: the log pipe did not take them in time",
                "dropped_lines": count,
            }
        )

    return report


def configure_logging(
    service: str, stream: Any = None, level: int = logging.INFO, *, start: bool = True
) -> QueuedLineHandler:
    """Send every log record of this process to `stream` (stderr) as JSON lines, never
    waiting for it. With `start=False` the lines wait until `handler.writer.start()` (a service
    starts writing once it has confined itself).
    """
    fd = (stream if stream is not None else sys.stderr).fileno()
    handler = QueuedLineHandler(LineWriter(fd, dropped_report(service), name=service))
    handler.setFormatter(JsonLineFormatter(service))
    if start:
        handler.writer.start()
    root = logging.getLogger()
    for old in root.handlers:
        old.close()
    root.handlers[:] = [handler]
    root.setLevel(level)
    # asyncua logs every retry at INFO; the gateways log link changes once themselves.
    for noisy in ("asyncua", "uvicorn.access"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return handler
