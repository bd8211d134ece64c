"""The per-install secret: made once with mode 0600, kept, and refused when others can read it."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from web._secret import SECRET_BYTES, SecretError, load_or_create_secret, secret_path


def test_the_first_start_makes_a_private_secret_and_later_ones_keep_it(tmp_path: Path) -> None:
    path = secret_path(tmp_path / "state")

    first = load_or_create_secret(path)
    second = load_or_create_secret(path)

    assert path == tmp_path / "state" / "web" / "secret"
    assert len(first) == SECRET_BYTES
    assert first == second
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    # No temporary file is left next to it.
    assert [p.name for p in path.parent.iterdir()] == ["secret"]


def test_two_installs_get_different_secrets(tmp_path: Path) -> None:
    assert load_or_create_secret(tmp_path / "a" / "secret") != load_or_create_secret(
        tmp_path / "b" / "secret"
    )


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644])
def test_a_secret_others_can_read_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "secret"
    load_or_create_secret(path)
    path.chmod(mode)

    with pytest.raises(SecretError, match="readable by others"):
        load_or_create_secret(path)


def test_a_secret_of_the_wrong_size_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "secret"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.write(fd, b"short")
    os.close(fd)

    with pytest.raises(SecretError, match="5 bytes"):
        load_or_create_secret(path)


def test_a_symlink_is_not_followed(tmp_path: Path) -> None:
    target = tmp_path / "elsewhere"
    load_or_create_secret(target)
    link = tmp_path / "secret"
    link.symlink_to(target)

    with pytest.raises(OSError):
        load_or_create_secret(link)
