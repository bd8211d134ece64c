"""`cell user ...`: users made, listed, changed and disabled from the command line."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest

from cell import Role
from cell._cli import _parser
from cell.approval import IdentityStore, identity_db_path, run_user_command
from tests.cell.approval.conftest import cheap_hasher

ROOT = Path(__file__).resolve().parents[3]


def _user(state_dir: Path, *words: str, stdin: str = "") -> int:
    args = _parser().parse_args(["user", *words, "--state-dir", str(state_dir)])
    return run_user_command(args, stdin=io.StringIO(stdin), hasher=cheap_hasher())


def _store(state_dir: Path) -> IdentityStore:
    return IdentityStore(identity_db_path(state_dir), cheap_hasher(), lambda: 0, "test")


def test_add_list_passwd_disable_enable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state = tmp_path / "state"
    assert _user(state, "list") == 0
    assert "no users yet" in capsys.readouterr().out

    assert (
        _user(
            state,
            "add",
            "Alice",
            "--role",
            "supervisor",
            "--role",
            "operator",
            "--password-stdin",
            stdin="correct horse\n",
        )
        == 0
    )
    assert capsys.readouterr().out == "user alice added with role(s) operator, supervisor\n"
    assert _user(state, "list") == 0
    line = capsys.readouterr().out
    assert line.startswith("alice") and "operator,supervisor" in line and "enabled" in line
    assert "$argon2" not in line

    store = _store(state)
    first_hash = store.password_hash("alice")
    assert first_hash is not None and first_hash.startswith("$argon2id$")
    assert store.user("alice") is not None
    assert store.user("alice").roles == {Role.OPERATOR, Role.SUPERVISOR}  # type: ignore[union-attr]

    assert _user(state, "passwd", "alice", "--password-stdin", stdin="battery staple\n") == 0
    assert store.password_hash("alice") != first_hash
    assert _user(state, "disable", "alice") == 0
    assert "disabled" in capsys.readouterr().out
    assert store.user("alice").disabled  # type: ignore[union-attr]
    assert _user(state, "disable", "alice") == 0
    assert "already disabled" in capsys.readouterr().out
    assert _user(state, "enable", "alice") == 0
    assert not store.user("alice").disabled  # type: ignore[union-attr]
    actions = [event.action for event in store.unledgered_events()]
    assert actions == [
        "identity.user_add",
        "identity.user_passwd",
        "identity.user_disable",
        "identity.user_enable",
    ]
    store.close()


@pytest.mark.parametrize(
    ("words", "stdin", "code", "message"),
    [
        (["add", "bob", "--role", "operator", "--password-stdin"], "short\n", 1, "at least 8"),
        (
            ["add", "bad name", "--role", "operator", "--password-stdin"],
            "long enough\n",
            1,
            "not allowed",
        ),
        (["add", "bob", "--role", "operator", "--password-stdin"], "", 2, "no password"),
        (["add", "bob", "--role", "operator"], "", 2, "use --password-stdin"),
        (["passwd", "nobody", "--password-stdin"], "long enough\n", 1, "no user 'nobody'"),
        (["disable", "nobody"], "", 1, "no user 'nobody'"),
    ],
)
def test_refusals_are_one_line_with_an_exit_code(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    words: list[str],
    stdin: str,
    code: int,
    message: str,
) -> None:
    assert _user(tmp_path / "state", *words, stdin=stdin) == code
    err = capsys.readouterr().err
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_a_second_add_of_the_same_name_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    words = ["add", "carol", "--role", "viewer", "--password-stdin"]
    assert _user(tmp_path / "s", *words, stdin="long enough\n") == 0
    assert _user(tmp_path / "s", *words, stdin="long enough\n") == 1
    assert "user 'carol' already exists" in capsys.readouterr().err


def test_typed_passwords_must_match(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    typed = iter(["first password", "other password"])
    monkeypatch.setattr("getpass.getpass", lambda prompt: next(typed))

    class _Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    args = _parser().parse_args(
        ["user", "add", "dave", "--role", "operator", "--state-dir", str(tmp_path)]
    )
    assert run_user_command(args, stdin=_Terminal(), hasher=cheap_hasher()) == 1
    assert "the two passwords differ" in capsys.readouterr().err
    store = _store(tmp_path)
    assert store.user("dave") is None
    store.close()


def test_the_cell_command_runs_it_and_rejects_an_unknown_role(tmp_path: Path) -> None:
    state = str(tmp_path / "state")
    unknown = subprocess.run(
        [
            sys.executable,
            "-m",
            "cell",
            "user",
            "add",
            "eve",
            "--role",
            "root",
            "--state-dir",
            state,
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=30,
        check=False,
    )
    assert unknown.returncode == 2 and "invalid choice: 'root'" in unknown.stderr
    listing = subprocess.run(
        [sys.executable, "-m", "cell", "user", "list", "--state-dir", state],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=30,
        check=False,
    )
    assert listing.returncode == 0, listing.stderr
    assert "no users yet" in listing.stdout
