"""`cell audit verify|export`: argparse wiring and the command runner."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Final

from cell.audit._export import EXPORT_FORMATS, ExportFormat, export
from cell.audit._ledger import (
    LedgerError,
    LedgerPaths,
    VerifyReport,
    default_head_path,
    ledger_paths,
    verify,
)

EXIT_OK: Final = 0
EXIT_TAMPERED: Final = 1
EXIT_USAGE: Final = 2
_FORMAT_NAMES: Final[dict[str, str]] = {"csv": "CSV", "json": "JSON Lines"}


class _UsageError(Exception):
    """The command line does not say where the ledger is."""


def _add_location_options(parser: argparse.ArgumentParser) -> None:
    # SUPPRESS keeps a --state-dir given to the top-level `cell` parser from being overwritten
    # by this subparser's default.
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=argparse.SUPPRESS,
        help="state directory; the ledger is <state-dir>/audit/ledger.sqlite3",
    )
    parser.add_argument("--db", type=Path, default=None, help="ledger database file")
    parser.add_argument("--key", type=Path, default=None, help="ledger MAC key file")
    parser.add_argument(
        "--head", type=Path, default=None, help="ledger head file (default: next to the key)"
    )


def add_audit_commands(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse.ArgumentParser:
    """Add `audit verify` and `audit export` to a parser's subcommands; return the audit parser."""
    audit = subparsers.add_parser(
        "audit",
        help="verify or export the tamper-evident audit ledger",
        description="Verify or export the tamper-evident audit ledger. "
        "Exit status: 0 intact, 1 tampered, 2 usage error.",
    )
    commands = audit.add_subparsers(dest="audit_command", metavar="{verify,export}")
    commands.required = True
    verify_parser = commands.add_parser(
        "verify", help="check every entry's MAC, the chain and the head", description=None
    )
    _add_location_options(verify_parser)
    export_parser = commands.add_parser(
        "export", help="write every entry, with its MACs, for auditors (and verify it)"
    )
    export_parser.add_argument(
        "--format",
        choices=EXPORT_FORMATS,
        required=True,
        help="csv (header row, parameters as JSON text) or json (JSON Lines, one entry a line)",
    )
    export_parser.add_argument(
        "--out", type=Path, default=None, help="file to write (default: standard output)"
    )
    _add_location_options(export_parser)
    return audit


def _resolve_paths(args: argparse.Namespace) -> LedgerPaths:
    state_dir: Path | None = getattr(args, "state_dir", None)
    layout = ledger_paths(state_dir) if state_dir is not None else None
    db: Path | None = getattr(args, "db", None) or (layout.db if layout else None)
    key: Path | None = getattr(args, "key", None) or (layout.key if layout else None)
    if db is None or key is None:
        raise _UsageError("say where the ledger is: --state-dir DIR, or --db FILE and --key FILE")
    head: Path | None = getattr(args, "head", None)
    return LedgerPaths(db=db, key=key, head=head or default_head_path(key))


def _entries(count: int) -> str:
    return f"{count} entry" if count == 1 else f"{count} entries"


def _verdict(report: VerifyReport) -> str:
    if report.ok:
        return f"ledger OK: {_entries(report.entries)}"
    if report.first_bad_seq is not None:
        return f"ledger FAILED at entry {report.first_bad_seq}: {report.reason}"
    return f"ledger FAILED: {report.reason}"


def _run_export(args: argparse.Namespace, paths: LedgerPaths) -> int:
    fmt: ExportFormat = args.format
    out_path: Path | None = getattr(args, "out", None)
    if out_path is None:
        report = export(paths.db, paths.key, fmt, sys.stdout, head_path=paths.head)
        sys.stdout.flush()
        # Standard output carries the data, so the verdict goes to standard error.
        print(
            f"exported {_entries(report.entries)} as {_FORMAT_NAMES[fmt]}; {_verdict(report)}",
            file=sys.stderr,
        )
        return EXIT_OK if report.ok else EXIT_TAMPERED
    # Write aside and rename, so a failed export never leaves a file that looks complete.
    partial = out_path.with_name(out_path.name + ".partial")
    try:
        with partial.open("w", encoding="utf-8", newline="") as out:
            report = export(paths.db, paths.key, fmt, out, head_path=paths.head)
        os.replace(partial, out_path)
    finally:
        partial.unlink(missing_ok=True)
    print(
        f"exported {_entries(report.entries)} to {out_path} as {_FORMAT_NAMES[fmt]}; "
        f"{_verdict(report)}"
    )
    return EXIT_OK if report.ok else EXIT_TAMPERED


def run_audit_command(args: argparse.Namespace) -> int:
    """Run a parsed `audit` command; print one line; return 0 intact, 1 tampered, 2 usage."""
    command = getattr(args, "audit_command", None)
    try:
        paths = _resolve_paths(args)
        if command == "verify":
            report = verify(paths.db, paths.key, head_path=paths.head)
            print(_verdict(report))
            return EXIT_OK if report.ok else EXIT_TAMPERED
        if command == "export":
            return _run_export(args, paths)
        raise _UsageError(f"unknown audit command {command!r}; use verify or export")
    except (_UsageError, LedgerError, OSError) as err:
        print(f"cell audit: error: {err}", file=sys.stderr)
        return EXIT_USAGE
