"""Where each key of a TOML document is written: tomllib gives values, never line numbers.

A light scan of the text, good for the documents drill files are (headers, `key = value` lines,
one-line inline tables), so a problem can name the line an engineer has to fix.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

KeyPath = tuple[str | int, ...]

# `[table]` or `[[array.of.tables]]` at the start of a line.
_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\[\]]+?)\s*\]\]?\s*(#.*)?$")
# A bare or quoted dotted key at the start of a line, then `=`.
_KEY_PART = r"(?:[A-Za-z0-9_-]+|\"[^\"\n]*\"|'[^'\n]*')"
_KEY = re.compile(rf"^\s*({_KEY_PART}(?:\s*\.\s*{_KEY_PART})*)\s*=")
_PARTS = re.compile(_KEY_PART)
# tomllib's messages end in "(at line N, column M)" or "(at end of document)".
_AT_LINE = re.compile(r"\(at line (\d+), column (\d+)\)$")
_AT_END = re.compile(r"\(at end of document\)$")


def _split_key(text: str) -> list[str]:
    return [part.strip("\"'") for part in _PARTS.findall(text)]


class KeyLines:
    """The 1-based line of each key path of one TOML text (`("steps", 2, "expect", "alarm")`)."""

    def __init__(self, text: str) -> None:
        self._lines = text.splitlines()
        self._first: dict[KeyPath, int] = {}
        self._array_counts: dict[tuple[str, ...], int] = {}
        self._scan()

    def _resolve(self, parts: Sequence[str]) -> KeyPath:
        # `[steps.expect]` belongs to the latest `[[steps]]`: insert its 1-based index.
        path: list[str | int] = []
        names: list[str] = []
        for part in parts:
            path.append(part)
            names.append(part)
            count = self._array_counts.get(tuple(names))
            if count is not None:
                path.append(count)
        return tuple(path)

    def _note(self, path: KeyPath, line: int) -> None:
        self._first.setdefault(path, line)

    def _scan(self) -> None:
        prefix: KeyPath = ()
        in_string: str | None = None
        for number, line in enumerate(self._lines, start=1):
            if in_string is not None:
                # Inside a multi-line string nothing is a key; it ends with an odd delimiter.
                if line.count(in_string) % 2 == 1:
                    in_string = None
                continue
            header = _HEADER.match(line)
            if header is not None:
                parts = _split_key(header.group(2))
                if header.group(1) == "[[":
                    names = tuple(parts)
                    self._array_counts[names] = self._array_counts.get(names, 0) + 1
                prefix = self._resolve(parts)
                self._note(prefix, number)
                continue
            key = _KEY.match(line)
            if key is None:
                continue
            parts = _split_key(key.group(1))
            for depth in range(1, len(parts) + 1):
                self._note((*prefix, *parts[:depth]), number)
            rest = line[key.end() :]
            for delimiter in ('"""', "'''"):
                if rest.count(delimiter) % 2 == 1:
                    in_string = delimiter

    @property
    def count(self) -> int:
        """How many lines the text has."""
        return len(self._lines)

    def line_of(self, path: KeyPath) -> int:
        """The line a key is written on, else the nearest enclosing table's, else line 1."""
        for depth in range(len(path), 0, -1):
            line = self._first.get(path[:depth])
            if line is None:
                continue
            # A key inside a one-line inline table (`alarm = {key = "x", colour = 1}`) is on its
            # table's line; a deeper key of a `[table]` section may sit on a line of its own.
            return line
        return 1

    def has(self, path: KeyPath) -> bool:
        """Whether the scan found the key itself (not just a table around it)."""
        return path in self._first


def syntax_error_line(message: str, line_count: int) -> tuple[int, str]:
    """The line a tomllib error names, and its message without the position."""
    at = _AT_LINE.search(message)
    if at is not None:
        return int(at.group(1)), f"{message[: at.start()].rstrip()} (column {at.group(2)})"
    end = _AT_END.search(message)
    if end is not None:
        return max(line_count, 1), f"{message[: end.start()].rstrip()} (at the end of the file)"
    return 1, message
