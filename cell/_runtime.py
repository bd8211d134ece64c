"""The service side of the launcher connection: receive grants, export, report ready, serve.

A service module's `__main__` calls `run_service(name, build)`. `build` gets a ServiceContext
(settings, clock, grants) and returns an async context manager that yields the capabilities the
service serves. The process ends when it is told to stop or when the launcher goes away, so a
dead launcher leaves no service behind.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import capnp

from cell import _schema as schema
from cell._caps import AuditWriterClient
from cell._clock import Clock, SystemClock
from cell._config import Settings
from cell._errors import CapabilityError, CapabilityRevoked, rpc_call
from cell._gc import collect_garbage, collect_on_the_loop_only
from cell._logging import configure_logging
from cell._logwriter import LineWriter, flush_forever
from cell._sandbox import Confinement, UnconfinedRefused, confine
from cell._types import AuditEntryDraft

log = logging.getLogger(__name__)
T = TypeVar("T")

# How long a process spawned ahead of its turn waits for the launcher to open its socket: the
# launcher gives the one service before it READY_TIMEOUT_S (30 s) to become ready.
SOCKET_WAIT_S = 120.0


@dataclass(frozen=True)
class Exports:
    """The capability servers a service hands to the launcher, by Capabilities field name."""

    servers: dict[str, Any] = field(default_factory=dict)


class Grants:
    """The capabilities the launcher granted this service; asking for any other one fails."""

    def __init__(self, caps: Any, granted: frozenset[str], host: Any) -> None:
        self._caps = caps
        self._granted = granted
        self._host = host
        self._fresh: dict[str, Any] = {}
        self._revoked: dict[str, asyncio.Event] = {name: asyncio.Event() for name in granted}

    @property
    def names(self) -> frozenset[str]:
        """The names of the granted capabilities."""
        return self._granted

    def raw(self, name: str) -> Any:
        """The capability client for `name`, for a typed facade to wrap."""
        if name not in self._granted:
            raise PermissionError(f"this service holds no {name!r} capability")
        if name in self._fresh:
            return self._fresh[name]
        return getattr(self._caps, name)

    def revoked(self, name: str) -> asyncio.Event:
        """Set when the launcher revokes the current grant of `name`; cleared by `regrant`."""
        return self._revoked[name]

    async def follow_revocations(self) -> None:
        """Long-poll the launcher and set `revoked(name)` the moment a grant is cut."""
        seen = 0
        while True:
            try:
                response = await self._host.revocations(seen)
            except capnp.KjException:
                return  # the launcher is gone; the service is shutting down anyway
            names = list(response.names)
            for name in names[seen:]:
                if name in self._revoked:
                    self._revoked[name].set()
            seen = int(response.count)

    @rpc_call
    async def regrant(self, name: str) -> Any:
        """A fresh wrapper for `name` after the old one was revoked; waits for its issuer."""
        if name not in self._granted:
            raise PermissionError(f"this service holds no {name!r} capability")
        response = await self._host.regrant(name)
        fresh = getattr(response.caps, name)
        self._fresh[name] = fresh
        self._revoked[name].clear()
        return fresh


@dataclass
class ServiceContext:
    """What a service gets at start: who it is, its settings, its clock and its grants."""

    name: str
    settings: Settings
    clock: Clock
    grants: Grants
    tasks: ServiceTasks
    # What the kernel enforces on this process (`cell._sandbox.confine`).
    confinement: Confinement | None = None

    def audit(self) -> AuditWriterClient:
        """The ledger writer minted for this service."""
        return AuditWriterClient(self.grants.raw("auditWriter"))

    def recorder(self) -> LedgerRecorder:
        """A ledger appender that survives a restart of the ledger service."""
        return LedgerRecorder(self)


class LedgerRecorder:
    """Records through the granted AuditWriter; asks for a fresh one once after a revocation."""

    def __init__(self, context: ServiceContext) -> None:
        self._context = context
        self._writer = context.audit()

    async def __call__(self, draft: AuditEntryDraft) -> int:
        """Append one entry and return its sequence number; raises when the ledger cannot."""
        try:
            return await self._writer.append(draft)
        except CapabilityRevoked:
            # A revoked wrapper refused the call before it reached the ledger, so asking again
            # cannot record the entry twice.
            self._writer = AuditWriterClient(await self._context.grants.regrant("auditWriter"))
            return await self._writer.append(draft)


class ServiceTasks:
    """The long-lived tasks of a service, in its TaskGroup; cancelled together at shutdown."""

    def __init__(self, group: asyncio.TaskGroup) -> None:
        self._group = group
        self._tasks: set[asyncio.Task[Any]] = set()

    def create_task(self, coro: Coroutine[Any, Any, T]) -> asyncio.Task[T]:
        """Start a task owned by the service."""
        task = self._group.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def cancel_all(self) -> None:
        """Cancel every task still running."""
        for task in list(self._tasks):
            task.cancel()


class ServiceStartError(Exception):
    """The service cannot start as installed or configured; the message says what to do.

    `run_service` logs it as one line and exits with code 2, without a traceback.
    """


BuildService = Callable[[ServiceContext], AbstractAsyncContextManager[Exports]]
# Start-up work that needs no other service (loading an information model, say), done before
# the process connects to the launcher, which spawns it ahead of its turn; it returns the build.
PrepareService = Callable[[Settings], Awaitable[BuildService]]


def _main_module() -> str:
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return str(spec.name) if spec is not None else ""


def _parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="a cell supervisor service (started by `cell run`)"
    )
    parser.add_argument("--host-socket", required=True, help="the launcher's socket for us")
    parser.add_argument("--settings", required=True, help="settings file written by the launcher")
    return parser.parse_args(argv)


def run_service(
    name: str,
    build: BuildService | None = None,
    argv: list[str] | None = None,
    *,
    prepare: PrepareService | None = None,
) -> None:
    """Run one service process until SIGTERM/SIGINT or until the launcher goes away.

    The service is `build`, or what `prepare` returns once it has done its start-up work.
    """
    if (build is None) == (prepare is None):
        raise TypeError("run_service takes either build or prepare")
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    # Log lines wait in memory until the writer starts, once the process is confined.
    collect_on_the_loop_only()  # before any thread starts (the log writer's)
    logs = configure_logging(name, start=False)
    settings = Settings.from_json(Path(args.settings).read_text())
    # Confined before anything else runs: no capability, no thread, no connection yet.
    try:
        confinement = confine(name, settings, module=_main_module())
    except UnconfinedRefused as unconfined:
        log.error("service %s cannot start: %s", name, unconfined)
        sys.exit(2)
    logs.writer.start()
    refusals: list[ServiceStartError] = []
    try:
        try:
            asyncio.run(
                capnp.run(
                    _serve(
                        name,
                        build,
                        prepare,
                        settings,
                        Path(args.host_socket),
                        confinement,
                        logs.writer,
                    )
                )
            )
        except* ServiceStartError as group:  # from prepare, or from build inside the TaskGroup
            refusals.extend(e for e in group.exceptions if isinstance(e, ServiceStartError))
    except KeyboardInterrupt:
        pass
    except CapabilityError as err:
        log.error("service %s stopped: %s", name, err)
        sys.exit(3)
    if refusals:
        for refusal in refusals:
            log.error("service %s cannot start: %s", name, refusal)
        sys.exit(2)


async def _flush_logs_forever(writer: LineWriter) -> None:
    """Lines stderr could not take at once go out as soon as it can, logged or not."""
    await flush_forever(lambda: [writer])


async def _serve(
    name: str,
    build: BuildService | None,
    prepare: PrepareService | None,
    settings: Settings,
    socket_path: Path,
    confinement: Confinement,
    log_writer: LineWriter,
) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    # Until it is connected the process only prepares and waits for its turn: a SIGTERM then
    # (the launcher giving up on a start) ends it at once.
    if prepare is not None:
        build = await _unless_stopped(prepare(settings), stop)
    stream = await _unless_stopped(_connect_to_launcher(socket_path), stop)
    if build is None or stream is None:
        return
    client = capnp.TwoPartyClient(stream)
    host = client.bootstrap().cast_as(schema.host.ServiceHost)
    response = await host.grants()
    caps = response.caps
    granted = frozenset(f for f in schema.CAPABILITY_INTERFACES if caps._has(f))
    grants = Grants(caps, granted, host)
    async with asyncio.TaskGroup() as group:
        tasks = ServiceTasks(group)
        tasks.create_task(_flush_logs_forever(log_writer))  # cancelled with the rest at the end
        tasks.create_task(collect_garbage())  # on this loop's thread only (cell/_gc.py)
        context = ServiceContext(name, settings, SystemClock(), grants, tasks, confinement)
        tasks.create_task(grants.follow_revocations())
        async with build(context) as exports:
            bundle = schema.host.Capabilities.new_message()
            for cap_name, server in exports.servers.items():
                setattr(bundle, cap_name, server)
            await host.export(bundle)
            await host.ready()
            log.info(
                "service ready",
                extra={"holds": sorted(granted), "confinement": confinement.as_dict()},
            )
            launcher_gone = asyncio.ensure_future(client.on_disconnect())
            stop_wait = asyncio.ensure_future(stop.wait())
            done, _ = await asyncio.wait({launcher_gone, stop_wait}, return_when="FIRST_COMPLETED")
            if launcher_gone in done:
                log.warning("launcher connection lost; shutting down")
            for pending in (launcher_gone, stop_wait):
                pending.cancel()
            tasks.cancel_all()


async def _unless_stopped(work: Awaitable[T], stop: asyncio.Event) -> T | None:
    """The result of `work`, or None (and `work` cancelled) once `stop` is set."""
    task = asyncio.ensure_future(work)
    stopped = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait({task, stopped}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stopped.cancel()
    if not task.done():
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return None
    return task.result()


async def _connect_to_launcher(path: Path) -> Any:
    """Connect to our socket, waiting while it is not there yet: the launcher spawns a process
    ahead of its turn, so its code is loaded by then, and opens the socket when it is its turn."""
    deadline = time.monotonic() + SOCKET_WAIT_S
    while True:
        try:
            return await capnp.AsyncIoStream.create_unix_connection(str(path))
        except (FileNotFoundError, ConnectionRefusedError):
            if time.monotonic() > deadline:
                raise CapabilityError(
                    f"the launcher did not open {path} within {SOCKET_WAIT_S:.0f} s"
                ) from None
            await asyncio.sleep(0.005)


@contextlib.asynccontextmanager
async def no_exports() -> AsyncIterator[Exports]:
    """For services that serve nothing over the launcher (they serve a network protocol)."""
    yield Exports()
