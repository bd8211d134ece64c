"""The local control interface of a running mock: newline-delimited JSON over a Unix socket.

Only the user who started the mock can reach it: the socket is mode 0600 in a directory that user
owns. It is how drills and `python -m mockplc inject` press buttons and break links.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import socket
import stat
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path

_log = logging.getLogger("mockplc.control")
_MAX_LINE_BYTES = 64 * 1024
# A full journal (10,000 entries of about 350 bytes) is one reply line; leave it ample room.
_MAX_REPLY_BYTES = 64 * 1024 * 1024

ControlHandler = Callable[[Mapping[str, object]], Awaitable[dict[str, object]]]


class ControlPathError(OSError):
    """The control socket path is unsafe or already in use."""


class ControlUnavailableError(ConnectionError):
    """No mock PLC answers at the control socket path."""


def default_control_path() -> Path:
    """`$XDG_RUNTIME_DIR/cell-mockplc.sock`, else `/tmp/cell-mockplc-$UID/control.sock`."""
    runtime_dir = os.environ.get("XDG_RUNTIME_DIR")
    if runtime_dir:
        return Path(runtime_dir) / "cell-mockplc.sock"
    return Path(f"/tmp/cell-mockplc-{os.getuid()}") / "control.sock"


def _check_directory(directory: Path) -> None:
    if not directory.exists():
        directory.mkdir(mode=0o700, parents=True)
    info = directory.lstat()
    if not stat.S_ISDIR(info.st_mode):
        raise ControlPathError(f"control directory {directory} is not a directory")
    if info.st_uid != os.getuid():
        raise ControlPathError(f"control directory {directory} is not owned by you")
    # Others may not be able to swap the socket under us, unless the sticky bit forbids it.
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not info.st_mode & stat.S_ISVTX:
        raise ControlPathError(f"control directory {directory} is writable by others")


def _answers(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.5)
        try:
            probe.connect(str(path))
        except OSError:
            return False
    return True


def prepare_control_path(path: Path) -> None:
    """Make `path` ready to bind: safe directory, no live mock there, stale socket removed."""
    _check_directory(path.parent)
    if not (path.exists() or path.is_symlink()):
        return
    if not stat.S_ISSOCK(path.lstat().st_mode):
        raise ControlPathError(f"{path} exists and is not a socket")
    if _answers(path):
        raise ControlPathError(f"a mock PLC is already running at {path}")
    path.unlink()


class ControlServer:
    """Serves control requests on a Unix socket, one JSON object per line each way."""

    def __init__(self, path: Path, handler: ControlHandler) -> None:
        self._path = path
        self._handler = handler
        self._server: asyncio.Server | None = None
        self._inode: int | None = None
        self._handlers: set[asyncio.Task[None]] = set()
        self._writers: set[asyncio.StreamWriter] = set()

    @property
    def path(self) -> Path:
        """Where the socket is bound."""
        return self._path

    async def start(self) -> None:
        """Bind the socket (mode 0600) and start serving."""
        prepare_control_path(self._path)
        self._server = await asyncio.start_unix_server(
            self._serve_connection, str(self._path), limit=_MAX_LINE_BYTES
        )
        os.chmod(self._path, 0o600)
        self._inode = self._path.lstat().st_ino

    async def aclose(self) -> None:
        """Stop serving and remove the socket if it is still ours; safe to repeat."""
        if self._server is not None:
            self._server.close()
            self._server = None
        for writer in list(self._writers):
            writer.transport.abort()
        if self._handlers:
            await asyncio.wait(list(self._handlers), timeout=1.0)
        if self._inode is not None:
            with contextlib.suppress(FileNotFoundError):
                if self._path.lstat().st_ino == self._inode:
                    self._path.unlink()
            self._inode = None

    async def _serve_connection(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        assert task is not None  # a stream handler always runs in a task
        self._handlers.add(task)
        self._writers.add(writer)
        try:
            while True:
                try:
                    line = await reader.readline()
                except ValueError:
                    await self._reply(writer, {"ok": False, "error": "request line too long"})
                    return
                if not line:
                    return
                await self._reply(writer, await self._answer(line))
        except ConnectionError:
            pass  # the client went away mid-reply
        finally:
            self._handlers.discard(task)
            self._writers.discard(writer)
            writer.close()

    async def _answer(self, line: bytes) -> dict[str, object]:
        try:
            request = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            return {"ok": False, "error": f"request is not JSON: {err}"}
        if not isinstance(request, dict):
            return {"ok": False, "error": "request must be a JSON object"}
        try:
            return await self._handler(request)
        except Exception as err:
            # One bad request must never take the mock down; the client gets the reason.
            _log.exception("control request failed")
            return {"ok": False, "error": f"internal error: {err}"}

    @staticmethod
    async def _reply(writer: asyncio.StreamWriter, reply: Mapping[str, object]) -> None:
        writer.write(json.dumps(reply, separators=(",", ":")).encode() + b"\n")
        await writer.drain()


def request_control(
    path: Path, request: Mapping[str, object], *, timeout_s: float = 3.0
) -> dict[str, object]:
    """Send one request to a running mock and return its reply (blocking)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
        conn.settimeout(timeout_s)
        try:
            conn.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as err:
            raise ControlUnavailableError(f"no mock PLC is running at {path}") from err
        except OSError as err:
            raise ControlUnavailableError(f"cannot reach a mock PLC at {path}: {err}") from err
        conn.sendall(json.dumps(dict(request)).encode() + b"\n")
        with conn.makefile("rb") as stream:
            try:
                line = stream.readline(_MAX_REPLY_BYTES)
            except TimeoutError as err:
                raise ControlUnavailableError(f"the mock PLC at {path} did not answer") from err
    if not line:
        raise ControlUnavailableError(f"the mock PLC at {path} closed the connection")
    if not line.endswith(b"\n"):
        raise ControlUnavailableError(f"the mock PLC at {path} sent a reply that was cut short")
    reply = json.loads(line)
    if not isinstance(reply, dict):
        raise ControlUnavailableError(f"the mock PLC at {path} sent a malformed reply")
    return reply
