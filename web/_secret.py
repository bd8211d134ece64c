"""The console's per-install secret (the CSRF key): made once, readable by its owner only."""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path

SECRET_BYTES = 32


class SecretError(Exception):
    """The secret file exists but cannot be trusted; the message says why and what to do."""


def secret_path(state_dir: Path) -> Path:
    """Where the console keeps its secret under the cell's state folder."""
    return state_dir / "web" / "secret"


def load_or_create_secret(path: Path) -> bytes:
    """Read the secret at `path`, or create it (32 random bytes, mode 0600) if there is none."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    try:
        return _read(path)
    except FileNotFoundError:
        pass
    _create(path)
    return _read(path)


def _create(path: Path) -> None:
    # Written in full to a private temporary file first and then linked into place, which fails
    # if the name exists: a crash leaves no half-written secret, and a second process racing
    # this one keeps the first secret instead of replacing it.
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(secrets.token_bytes(SECRET_BYTES))
            file.flush()
            os.fsync(file.fileno())
        with contextlib.suppress(FileExistsError):
            os.link(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def _read(path: Path) -> bytes:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    with os.fdopen(fd, "rb") as file:
        info = os.fstat(file.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise SecretError(f"{path} is not a regular file")
        if info.st_uid != os.getuid():
            raise SecretError(f"{path} belongs to uid {info.st_uid}, not to this service's user")
        if info.st_mode & 0o077:
            raise SecretError(
                f"{path} is readable by others (mode {stat.S_IMODE(info.st_mode):o}), so it may "
                "be known; delete it and restart the console to have a new one made"
            )
        secret = file.read(SECRET_BYTES + 1)
    if len(secret) != SECRET_BYTES:
        raise SecretError(f"{path} holds {len(secret)} bytes, not {SECRET_BYTES}; delete it")
    return secret
