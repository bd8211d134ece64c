"""Export the whole ledger for auditors, verifying it on the way out."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Final, Literal, TextIO

from cell.audit._ledger import COLUMNS, StrPath, VerifyReport, _stream_check

ExportFormat = Literal["csv", "json"]
EXPORT_FORMATS: Final[tuple[ExportFormat, ...]] = ("csv", "json")


def _json_line(row: tuple[object, ...]) -> str:
    record = dict(zip(COLUMNS, row, strict=True))
    # Parameters become a nested object for readability; their stored text re-encodes to the
    # same bytes with the documented canonical encoding, so the MAC still checks. A tampered
    # value that is not a JSON object is written as the raw string the ledger holds.
    text = record["parameters"]
    if isinstance(text, str):
        try:
            parsed = json.loads(text)
        except ValueError:
            parsed = None
        if isinstance(parsed, dict):
            record["parameters"] = parsed
    return json.dumps(record, ensure_ascii=False) + "\n"


def export(
    db_path: StrPath,
    key_path: StrPath,
    fmt: ExportFormat,
    out: TextIO,
    *,
    head_path: StrPath | None = None,
) -> VerifyReport:
    """Write every entry, mac columns included, to `out`; return the verdict on what was written.

    `csv` writes a header row and the parameters as their stored JSON text; `json` writes JSON
    Lines (one object per entry). Open `out` with `newline=""` for CSV. Tampered entries are
    exported too, so the auditor sees exactly what the ledger holds.
    """
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"export format must be one of {', '.join(EXPORT_FORMATS)}, not {fmt!r}")
    if fmt == "csv":
        writer = csv.writer(out)
        writer.writerow(COLUMNS)

        def write_csv(row: tuple[object, ...]) -> None:
            writer.writerow(row)

        on_row = write_csv
    else:

        def write_json(row: tuple[object, ...]) -> None:
            out.write(_json_line(row))

        on_row = write_json
    return _stream_check(
        Path(db_path),
        Path(key_path),
        Path(head_path) if head_path is not None else None,
        on_row,
    )
