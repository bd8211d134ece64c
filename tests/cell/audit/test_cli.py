"""`cell audit verify|export`: exit codes and the one line a user reads."""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Callable
from pathlib import Path

import pytest

from cell.audit import LedgerPaths, add_audit_commands, run_audit_command

N = 10


def _parser() -> argparse.ArgumentParser:
    """A tiny stand-in for the `cell` command line."""
    parser = argparse.ArgumentParser(prog="cell")
    parser.add_argument("--state-dir", type=Path, default=None)
    commands = parser.add_subparsers(dest="command", required=True)
    add_audit_commands(commands)
    return parser


def _run(*argv: str) -> int:
    return run_audit_command(_parser().parse_args(list(argv)))


def _state(paths: LedgerPaths) -> str:
    return str(paths.db.parent.parent)


def test_verify_intact(filled: LedgerPaths, capsys: pytest.CaptureFixture[str]) -> None:
    assert _run("audit", "verify", "--state-dir", _state(filled)) == 0
    assert capsys.readouterr().out == f"ledger OK: {N} entries\n"


def test_state_dir_given_to_the_top_level_parser(
    filled: LedgerPaths, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run("--state-dir", _state(filled), "audit", "verify") == 0
    assert capsys.readouterr().out == f"ledger OK: {N} entries\n"


def test_verify_with_explicit_files(
    filled: LedgerPaths, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["audit", "verify", "--db", str(filled.db), "--key", str(filled.key)]
    assert _run(*args) == 0
    assert capsys.readouterr().out.startswith("ledger OK")


def test_verify_from_a_namespace(filled: LedgerPaths, capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(
        audit_command="verify", state_dir=Path(_state(filled)), db=None, key=None, head=None
    )
    assert run_audit_command(args) == 0
    assert capsys.readouterr().out == f"ledger OK: {N} entries\n"


def test_verify_tampered(
    filled: LedgerPaths, tamper: Callable[..., None], capsys: pytest.CaptureFixture[str]
) -> None:
    tamper(filled.db, "UPDATE ledger SET result = 'rejected:late' WHERE seq = 5")
    assert _run("audit", "verify", "--state-dir", _state(filled)) == 1
    assert capsys.readouterr().out == "ledger FAILED at entry 5: mac mismatch\n"


def test_verify_truncated(
    filled: LedgerPaths, tamper: Callable[..., None], capsys: pytest.CaptureFixture[str]
) -> None:
    tamper(filled.db, "DELETE FROM ledger WHERE seq > 8")
    assert _run("audit", "verify", "--state-dir", _state(filled)) == 1
    assert capsys.readouterr().out == (
        "ledger FAILED at entry 9: tail truncated: head says 10, ledger ends at 8\n"
    )


def test_verify_without_head(filled: LedgerPaths, capsys: pytest.CaptureFixture[str]) -> None:
    filled.head.unlink()
    assert _run("audit", "verify", "--state-dir", _state(filled)) == 1
    assert capsys.readouterr().out == "ledger FAILED: head file missing\n"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["audit", "verify", "--state-dir", "/nonexistent/state"], "not found"),
        (["audit", "verify"], "say where the ledger is"),
        (["audit", "verify", "--db", "/nonexistent/ledger.sqlite3"], "say where the ledger is"),
    ],
)
def test_usage_errors_exit_2_without_a_traceback(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run(*argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("cell audit: error: ")
    assert message in captured.err
    assert "Traceback" not in captured.err


def test_insecure_key_exits_2(filled: LedgerPaths, capsys: pytest.CaptureFixture[str]) -> None:
    filled.key.chmod(0o644)
    assert _run("audit", "verify", "--state-dir", _state(filled)) == 2
    assert "0644" in capsys.readouterr().err


def test_export_csv_to_a_file(
    filled: LedgerPaths, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "audit.csv"
    argv = ["audit", "export", "--format", "csv", "--out", str(out), "--state-dir", _state(filled)]
    assert _run(*argv) == 0
    assert capsys.readouterr().out == (
        f"exported {N} entries to {out} as CSV; ledger OK: {N} entries\n"
    )
    with out.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    assert len(rows) == N + 1
    assert rows[0][-2:] == ["prev_mac", "mac"]
    assert not out.with_name("audit.csv.partial").exists()


def test_export_json_to_stdout_keeps_the_verdict_off_the_data(
    filled: LedgerPaths, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run("audit", "export", "--format", "json", "--state-dir", _state(filled)) == 0
    captured = capsys.readouterr()
    assert [json.loads(line)["seq"] for line in captured.out.splitlines()] == list(range(1, N + 1))
    assert captured.err == f"exported {N} entries as JSON Lines; ledger OK: {N} entries\n"


def test_export_tampered_exits_1_and_still_writes(
    filled: LedgerPaths,
    tamper: Callable[..., None],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    tamper(filled.db, "DELETE FROM ledger WHERE seq = 2")
    out = tmp_path / "audit.jsonl"
    argv = ["audit", "export", "--format", "json", "--out", str(out), "--state-dir", _state(filled)]
    assert _run(*argv) == 1
    assert capsys.readouterr().out.endswith(
        "ledger FAILED at entry 2: sequence gap: entry 2 missing\n"
    )
    assert len(out.read_text(encoding="utf-8").splitlines()) == N - 1


def test_export_to_an_unwritable_place_exits_2(
    filled: LedgerPaths, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "missing-dir" / "audit.csv"
    argv = ["audit", "export", "--format", "csv", "--out", str(out), "--state-dir", _state(filled)]
    assert _run(*argv) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_export_needs_a_format(filled: LedgerPaths, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        _run("audit", "export", "--state-dir", _state(filled))
    assert exited.value.code == 2
    assert "--format" in capsys.readouterr().err


def test_audit_needs_a_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        _run("audit")
    assert exited.value.code == 2
    assert "verify,export" in capsys.readouterr().err
