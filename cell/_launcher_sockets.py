"""The launcher's socket for one service: only the process spawned for that slot is served.

Each service has a folder of its own in the run directory (0700, its user's when the launcher
runs as root) with one Unix socket in it. A connection is served only when the kernel says
(SO_PEERCRED) it comes from the pid the launcher spawned for this generation of the service,
and from its uid; anything else, such as a process racing a restarted service to its socket to
be handed its capabilities, is closed at once, logged and ledgered (`launcher.socket_refused`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import struct
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import capnp

from cell._launcher_host import Instance

log = logging.getLogger("cell.launcher")

_UCRED = struct.Struct("3i")
Record = Callable[[str, str, dict[str, object]], Awaitable[None]]


def peer_credentials(conn: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end, as the kernel recorded at connect."""
    pid, uid, gid = _UCRED.unpack(
        conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size)
    )
    return pid, uid, gid


def open_listener(path: Path, *, owner: tuple[int, int] | None = None) -> socket.socket:
    """A listening Unix socket at `path` (0600; chowned to `owner` when given)."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    # Bound under a name the service does not wait for, made its own, then renamed: its
    # process (spawned ahead, polling for the path) never meets a socket it may not open.
    staging = path.with_name(path.name + ".new")
    with contextlib.suppress(FileNotFoundError):
        staging.unlink()
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    listener.bind(str(staging))
    os.chmod(staging, 0o600)
    if owner is not None:
        os.chown(staging, *owner)
    listener.listen(8)
    listener.setblocking(False)
    os.rename(staging, path)
    return listener


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


async def serve_slot(
    instance: Instance,
    expected_uid: int,
    bootstrap: Callable[[], Any],
    record: Record,
) -> None:
    """Accept connections on the slot's listener until it is closed; serve the right one."""
    listener = instance.listener
    assert listener is not None
    loop = asyncio.get_running_loop()
    while True:
        try:
            conn, _ = await loop.sock_accept(listener)
        except OSError:
            return  # the listener was closed: the instance ended
        pid, uid, _gid = peer_credentials(conn)
        process = await instance.spawned
        name = instance.spec.name
        if instance.connected or pid != process.pid or uid != expected_uid:
            conn.close()
            why = (
                "the slot is already connected"
                if instance.connected and pid == process.pid
                else "not the process spawned for this slot"
            )
            details: dict[str, object] = {
                "service": name,
                "generation": instance.generation,
                "peer_pid": pid,
                "peer_uid": uid,
                "peer_comm": _comm(pid),
                "expected_pid": process.pid,
                "expected_uid": expected_uid,
                "reason": why,
            }
            log.warning("refused a connection to the socket of %s: %s", name, why, extra=details)
            await record("launcher.socket_refused", "refused", details)
            continue
        instance.connected = True
        stream = await capnp.AsyncIoStream.create_unix_connection(sock=conn)
        instance.rpc = capnp.TwoPartyServer(stream, bootstrap=bootstrap())


def close_slot(instance: Instance) -> None:
    """Stop accepting on the slot (its process ended or is being stopped)."""
    if instance.accepting is not None:
        instance.accepting.cancel()
        instance.accepting = None
    if instance.listener is not None:
        instance.listener.close()
        instance.listener = None
